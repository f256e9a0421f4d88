"""cellgate measurement services: the camera pose service and (in vision.laser) the laser normal service.

They publish over Zenoh and know nothing of CAN.

Camera pose (docs/vision.md, paper 000 section 3.2):
  camera      pinhole model, distortion, frame-B conventions (camera on the nacelle axis)
  target      the concentric-ring target from config (colour rule: docs/config.md, target)
  render      the simulated camera (anti-aliased ray casting, noise, blur, light, occlusion, clutter)
  ellipse     stage 1: ring-edge ellipses, eccentricity-corrected conic pose
  lowrank     stage 2: TILT on the polar unfolding (inexact ALM); stage 3: tracking by matching
  measure     the staged pipeline (PoseMeter -> PoseResult, roll never measured)
  sim_camera  frames on cell/<id>/camera/image;  service: poses on cell/<id>/vision/pose
"""
