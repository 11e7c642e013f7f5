"""The one simulated world (room, patient, camera, tissue, operator) and its ground truth."""
