"""Robot kinematics that real and simulated robots share.

``dh`` (modified-DH tables, the dVRK PSM's nominal table and its true-table offsets, URDF from a table),
``fk`` (URDF chains, serial paths, DH Jacobians), ``ik`` (projected Levenberg-Marquardt, tolerances),
``psm`` and ``panda`` (FK/IK of the two arms), ``fits`` (least-squares circle, sphere, line, plane).
"""
