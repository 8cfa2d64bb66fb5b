"""Robot side of anyokp-servo: pose from keypoints, instance choice, UR5 kinematics and control, backends, the pick."""
