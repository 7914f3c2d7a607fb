"""Layer 1, the model: quaternions (``quat``), axis conventions (``frames``), skeletons with their animation
(``skeleton``), what a sensor calibration is and how it is fitted (``calibration``, ``calibration_fit``: shared by the
device and the host, which may not import each other), and the numerics numpy lacks (``numerics``). Pure numpy: no
files, no threads, no devices."""

#: The six Tait-Bryan rotation orders an Euler conversion or a BVH channel list may name (``quat`` does the maths;
#: defined here, numpy-free, so the command line can offer them without loading numpy).
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
