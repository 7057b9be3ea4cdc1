"""The FastAPI service and the MAVLink bridge (built in the service and MAVLink issues)."""
