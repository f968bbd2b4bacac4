"""The engine under every command: assembly (a UAV's vehicle, agent and their configs from a
scenario and run options), stepping (the lockstep loop and its shards) and supervision (the
child processes of `up`). It stands on the shells (vehicle_sim, onboard, clock, gcs), `wire`
and `formation_core`; only the commands in `launcher/` import it."""
