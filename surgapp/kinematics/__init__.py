"""Robot kinematics that real and simulated robots share: DH tables, forward and inverse kinematics, fits."""
