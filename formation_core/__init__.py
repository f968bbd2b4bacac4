"""formation_core: the RQPSO-FSM-DMPC method as a pure library.

No sockets, no zenoh, no pymavlink, no clocks: time is passed in. One module per concept:
`scenario` (configuration), `geometry`, `vehicle` (model (1)-(3)), `reference` (virtual
leader (4), slots (6)), `threats` ((7)-(12)), `constraints` ((13)-(14)), `dmpc` ((15)-(18)),
`optimizers` ((19)-(32)), `fsm` (Section 5), `plan`, `record`, `metrics`.
"""
