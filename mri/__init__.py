"""Pre-operative model: load NIfTI/DICOM MRI, segment skin markers and lesions, breast surface mesh, phantom.

Pure: functions and small frozen dataclasses on numpy arrays. Never imports `app` or `device`.
Coordinates are scanner RAS millimetres.
"""
