"""3D kinematic chains (issue #9): rig files, simulation, fusion with the C++ chain filter,
comparison and export."""
