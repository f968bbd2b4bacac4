"""Wire contracts shared by the processes: links, lockstep clock, ports, run files, the
zenoh keys and sessions, the plan payload.

Pure of any process: the vehicle, the agent, the clock and the ground station import this
package and formation_core, never each other.
"""
