"""The simulated fleet: vehicles that fly the batched physics and speak MAVLink 2 like PX4 SITL.

- ``stack``: the flight stack, batched over vehicles (arm, takeoff, hold, offboard, mission, return,
  position mode, land), with ``trajectory`` (the auto modes' jerk-limited reference), ``auto`` (their
  goals: hold / reposition, return, sticks), ``mission`` (uploaded missions) and ``script`` (scenarios'
  setpoint tables);
- ``link``: its MAVLink 2 side (streams, commands and ACKs, one UDP socket per vehicle, the real-time
  loop), with ``mission_link`` (the mission protocol) and ``nav_link`` (reposition, return, setpoints in
  every frame, manual control);
- ``scenario``: fleet scenarios from TOML (``scenarios/*.toml``) and the built-in ones;
- ``px4``: PX4's flight modes, landed states and the parameters the stack copies.
"""
