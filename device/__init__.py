"""The hand-mounted needle guide: steering law, gear kinematics, serial protocol, host link, firmware, simulator.

Never imports `app`.
"""
