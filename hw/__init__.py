"""Devices: the camera interface, its backends (sim, replay) and the frame record.

``hw`` is the lowest layer of tofcell; ``calib``, ``models`` and ``app`` build on it.
"""
