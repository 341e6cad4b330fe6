"""The gvio simulator: a procedural town, a car-like drive through it, rendered camera images,
IMU, GNSS with scripted faults, synthetic local odometry and ground truth, written as a gvio log."""
