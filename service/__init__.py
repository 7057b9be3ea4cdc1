"""The FastAPI service: REST forecasts, the MAVLink bridge, live forecasts and conflicts, the stream, auth."""
