"""Stereo visual odometry -> keyframes."""
