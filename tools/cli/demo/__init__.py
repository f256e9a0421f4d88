"""`cellgate demo`: the whole simulated cell on the embedded default, with and without vision correction.

One run is: the gateway daemon with the simulated drives on python-can's virtual bus (in this
process), and, for the corrected run, the camera simulator fed by the cell plant (cellgate.demo.plant)
and the vision service, each a separate process talking Zenoh on loopback. The nacelle is off its
calibration by a known error; the run's final error is measured against the true nacelle.
"""
