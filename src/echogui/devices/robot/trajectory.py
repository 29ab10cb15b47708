"""UR moveL / moveJ paths and time profiles: `core.trajectory` (pure; the safety gate samples
them). Kept under this name for the simulated controller's imports."""

from echogui.core.trajectory import JointPath, LinearPath, PathMotion, TrapezoidProfile  # noqa: F401
