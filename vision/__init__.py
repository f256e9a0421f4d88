"""cellgate measurement services: the camera pose service and (in vision.laser) the laser normal service.

They publish over Zenoh and know nothing of CAN.
"""
