"""The simulated fleet: vehicles that fly the batched physics and speak MAVLink 2 like PX4 SITL.

- ``stack``: the flight stack, batched over vehicles (arm, takeoff, hold, offboard, mission, land);
- ``link``: its MAVLink 2 side (streams, commands and ACKs, one UDP socket per vehicle, the real-time loop);
- ``scenario``: fleet scenarios from TOML (``scenarios/*.toml``) and the built-in ones;
- ``px4``: PX4's flight modes, landed states and the defaults the stack copies.
"""
