"""stackcause: physics-grounded causal reasoning for robot block stacking."""

__version__ = "0.1.0"
