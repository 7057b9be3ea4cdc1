"""The MAVLink bridge: UDP listeners, a fast decoder, per-vehicle tracks, and the flight recorder."""
