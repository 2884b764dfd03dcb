"""Test set-up of the client SDK tests."""

import sys
from pathlib import Path

# The shared fakes live beside the tests; pytest's importlib mode does not put this
# directory on sys.path by itself.
_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)
