"""The real-time CSP loop: its clock, the cycle statistics, the motion playback."""
