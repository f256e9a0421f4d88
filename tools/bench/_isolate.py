"""Imported first by the benchmarks that are run as scripts: their directory comes first on sys.path,
and its vision.py, laser.py and drives.py would stand in for the packages of the same names."""

import os
import sys

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
