"""Models of the world outside the computer, for the simulator: camera optics, breast tissue.

Pure functions of their inputs and a seed; used by the simulated frame source, the tests and the study.
"""
