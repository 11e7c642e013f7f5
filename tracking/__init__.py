"""Per-frame geometry: stereo calibration, IR blobs, stereo matching/triangulation, labelling, registration.

Pure: functions and small frozen dataclasses on numpy arrays; no threads, sockets or GUI. Never imports
`app` or `device`. Units: mm, degrees, seconds; transforms named `T_target_source`.
"""
