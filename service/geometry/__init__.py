"""Camera geometry shared by serving and by the training data engine.

Frames follow API.md: the camera frame is the OpenCV optical frame (+x right, +y down,
+z forward), the base frame is the robot's (+z up), ``p_base = T_base_cam @ p_cam``.
"""
