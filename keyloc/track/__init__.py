"""Tracking: a constant-velocity Kalman filter on the pose fed by keyloc's PnP covariances (filter.py), the per-frame
loop (tracker.py), rendered test sequences (sequence.py) and their scores (metrics.py); docs/guide/track.md."""
