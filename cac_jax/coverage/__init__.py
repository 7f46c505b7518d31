"""Coverage of the conformal Q-intervals, checked empirically: `theorems` (Theorems 1 and 2 by
random splits of held-out scores), `synthetic` (scores with a known law), `runs` (a frozen agent
and its data: a reloaded run directory or a tiny in-process run), `critics` (Q1, V and the held-out
residual scores of a csac-layout agent), `returns` (Monte Carlo returns from rollouts) and
`policy` (coverage at the policy's own actions)."""
