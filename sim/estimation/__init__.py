"""What a robot makes of its readings: the pose EKF, stripe detection, the occupancy grid."""
