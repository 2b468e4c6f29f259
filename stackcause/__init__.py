"""stackcause: physics-grounded causal reasoning for robot block stacking."""

__version__ = "0.1.0"

from .client import Client
from .errors import StackcauseError
from .tower import Block, Tower, load_tower, parse_tower

__all__ = ["Block", "Client", "StackcauseError", "Tower", "load_tower", "parse_tower"]
