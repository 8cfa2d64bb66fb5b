"""Robot backends behind one interface: MuJoCo sim and ur-rtde (real UR5 or URSim)."""
