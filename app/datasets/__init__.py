"""Converters of public datasets into gvio logs, run through ``gvio import --format NAME SRC OUT.mcap``.

* ``comma2k19``: a comma2k19 segment (phone IMU, u-blox fixes, CAN speed, global_pose truth);
  ``/odom`` is dead reckoning from CAN speed + gyro (``estimator.odometry``).
* ``kitti``: a KITTI odometry clip with its raw OXTS data (grey camera, 10 Hz OXTS as IMU,
  noisy GNSS made from the OXTS position, ground truth from the odometry poses).
"""
