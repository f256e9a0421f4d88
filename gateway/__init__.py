"""cellgate gateway: config, kinematics, trajectory, correction, CANopen master and the real-time loop."""
