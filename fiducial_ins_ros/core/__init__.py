"""The filter core: numpy, scipy and optionally numba only (no rclpy, no cv2, no message types).

Times are plain float seconds. Frames are in the names: ``D_BG`` maps G coordinates to B
coordinates, ``r_G_BG`` is the position of B's origin relative to G in G coordinates.
"""
