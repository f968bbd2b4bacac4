"""The optimisers' constants the paper gives (Section 7), in one place: the scenario's
`[dmpc]` defaults and the optimisers' keyword defaults both read them."""

from __future__ import annotations

PARTICLES = 20  # swarm size M
ITERATIONS = 400  # iterations per solve
D_LOW = 0.0004  # diversity threshold d_low of (29)-(30)
MUTATION_L = 0.000012  # mutation scale l of the divergence step
B_DIVERGENCE = 1.8  # contraction-expansion coefficient while divergent
