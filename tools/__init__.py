"""Developer tools of a checkout, not installed: benchmarks and the vcan (User-Mode Linux) harness.

The command line in tools/cli/ installs as the package `cellgate` (pyproject: package-dir).
"""
