"""Compiled (numba) math shared by the IK solver kernel and the differential-IK tick.

One home for each piece: SO(3) helpers (:mod:`.lie`), forward kinematics and the world-aligned
linearisation of a flat chain (:mod:`.chain`), the damped least-squares step (:mod:`.dls`) and
the 2 pi rules of joints that turn (:mod:`.turns`). Pure: arrays in, arrays out, no I/O.
"""
