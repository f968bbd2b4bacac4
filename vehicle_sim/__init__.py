"""vehicle_sim: simulated MAVLink 2 fixed-wing vehicles flying formation_core's plant.

Pure logic (`autopilot`, `router`, `params`, `streams`, `mission`, `messages`, `signing`)
is fed decoded messages and the simulated time; the I/O shell (`link`, `host`, `cli`) owns
sockets and the clock. docs/VEHICLE.md is the reference.
"""
