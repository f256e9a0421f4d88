"""Subcommand registry: every module here defines `register(subparsers)`.

A module adds its parser(s) and sets `func=handler` on them; the handler takes the parsed
arguments and returns an exit status. Heavy imports (OpenCV, Zenoh, canopen) belong inside the
handlers, so `cellgate ik` stays quick.
"""
