"""The one set of query defaults, shared by the CLI, :class:`stackcause.Client` and the API.

The coordinator fills a field a request leaves out with the value here, the
Client's keyword arguments default to it, and every CLI option does too, so a
query means the same thing whichever way it is asked (docs/api.md, "Defaults").

Noise defaults to none: a noise model belongs to the robot's sensor and gripper,
and a query without one is deterministic (one rollout of the observed tower,
answered as such, with no interval). Pass the sigmas your robot has.
"""

from __future__ import annotations

BACKEND = "mujoco"
"""The coordinator's default backend (``stackcause serve --backend`` changes it)."""

SEED = 0

SAMPLES = 200
"""``stability``: Monte Carlo samples of the true state."""

SENSOR_SIGMA_M = 0.0
SENSOR_SIGMA_YAW_RAD = 0.0
ACTUATION_SIGMA_M = 0.0
ACTUATION_SIGMA_YAW_RAD = 0.0

GRID = 11
"""``placement``: N x N candidate positions on the support's top face."""
THRESHOLD = 0.9
SAMPLES_PER_CANDIDATE = 100
STRATEGY = "centroid"
GIVEN_STANDING = True
"""``placement`` and ``explain``: condition the belief on the observed tower standing."""

EXPLAIN_SAMPLES = 1000
"""``explain``: abduction samples."""

TIMEOUT_S = 600.0
"""How long a client waits for one answer before it cancels the query."""
