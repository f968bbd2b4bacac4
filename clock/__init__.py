"""The lockstep clock: `formation-sitl clock` (cli) and its logic (core)."""
