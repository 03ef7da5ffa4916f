"""Fixtures of the bad-input tests (defined in reliability_helpers.py)."""
from reliability_helpers import (nan_checkpoint, tiny_checkpoint, truncated_checkpoint,  # noqa: F401
                                 user_folder)
