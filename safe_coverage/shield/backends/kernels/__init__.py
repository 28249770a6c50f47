"""The kernels of the torch backend, one method per module (batched, any device).

- `projection` -- the projection form every kernel solves, unit rows, tolerances.
- `enumeration` -- active-set enumeration, exact for `n <= 2`.
- `planar` -- the planar working-set method, exact for `n <= 2`, in fixed-shape steps.
- `active_set` -- the dual active set (Goldfarb-Idnani), any `n`.
- `interior_point` -- a primal-dual interior point with an active-set polish, any `n`.

The native backend runs the dual active set in C on the same projection form.
"""
