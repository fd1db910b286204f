# Default marker map: 11 x 11 AprilTag 36h11 markers, 1 m apart over a 10 m x 10 m floor.
# Regenerate or make other grids with: fiducial_ins make-map --help
# Each marker: position [x, y, z] of its centre in the world frame [m]; optional size (black-square
# edge) [m] and orientation_xyzw, the quaternion rotating marker-frame vectors into the world frame
# (marker x right and y up in the printed image, z out of its face, as OpenCV's ArUco frame).
# Without orientation_xyzw a marker lies in the floor facing up (+z), its x along the world's x:
# the filter's start from a single marker and its marker-yaw update use this orientation, so a
# marker mounted otherwise (on a wall, or turned in the floor) must say so.
dictionary: DICT_APRILTAG_36h11
default_size: 0.2
markers:
  0:
    position: [-5.0, -5.0, 0.0]
  1:
    position: [-4.0, -5.0, 0.0]
  2:
    position: [-3.0, -5.0, 0.0]
  3:
    position: [-2.0, -5.0, 0.0]
  4:
    position: [-1.0, -5.0, 0.0]
  5:
    position: [0.0, -5.0, 0.0]
  6:
    position: [1.0, -5.0, 0.0]
  7:
    position: [2.0, -5.0, 0.0]
  8:
    position: [3.0, -5.0, 0.0]
  9:
    position: [4.0, -5.0, 0.0]
  10:
    position: [5.0, -5.0, 0.0]
  11:
    position: [-5.0, -4.0, 0.0]
  12:
    position: [-4.0, -4.0, 0.0]
  13:
    position: [-3.0, -4.0, 0.0]
  14:
    position: [-2.0, -4.0, 0.0]
  15:
    position: [-1.0, -4.0, 0.0]
  16:
    position: [0.0, -4.0, 0.0]
  17:
    position: [1.0, -4.0, 0.0]
  18:
    position: [2.0, -4.0, 0.0]
  19:
    position: [3.0, -4.0, 0.0]
  20:
    position: [4.0, -4.0, 0.0]
  21:
    position: [5.0, -4.0, 0.0]
  22:
    position: [-5.0, -3.0, 0.0]
  23:
    position: [-4.0, -3.0, 0.0]
  24:
    position: [-3.0, -3.0, 0.0]
  25:
    position: [-2.0, -3.0, 0.0]
  26:
    position: [-1.0, -3.0, 0.0]
  27:
    position: [0.0, -3.0, 0.0]
  28:
    position: [1.0, -3.0, 0.0]
  29:
    position: [2.0, -3.0, 0.0]
  30:
    position: [3.0, -3.0, 0.0]
  31:
    position: [4.0, -3.0, 0.0]
  32:
    position: [5.0, -3.0, 0.0]
  33:
    position: [-5.0, -2.0, 0.0]
  34:
    position: [-4.0, -2.0, 0.0]
  35:
    position: [-3.0, -2.0, 0.0]
  36:
    position: [-2.0, -2.0, 0.0]
  37:
    position: [-1.0, -2.0, 0.0]
  38:
    position: [0.0, -2.0, 0.0]
  39:
    position: [1.0, -2.0, 0.0]
  40:
    position: [2.0, -2.0, 0.0]
  41:
    position: [3.0, -2.0, 0.0]
  42:
    position: [4.0, -2.0, 0.0]
  43:
    position: [5.0, -2.0, 0.0]
  44:
    position: [-5.0, -1.0, 0.0]
  45:
    position: [-4.0, -1.0, 0.0]
  46:
    position: [-3.0, -1.0, 0.0]
  47:
    position: [-2.0, -1.0, 0.0]
  48:
    position: [-1.0, -1.0, 0.0]
  49:
    position: [0.0, -1.0, 0.0]
  50:
    position: [1.0, -1.0, 0.0]
  51:
    position: [2.0, -1.0, 0.0]
  52:
    position: [3.0, -1.0, 0.0]
  53:
    position: [4.0, -1.0, 0.0]
  54:
    position: [5.0, -1.0, 0.0]
  55:
    position: [-5.0, 0.0, 0.0]
  56:
    position: [-4.0, 0.0, 0.0]
  57:
    position: [-3.0, 0.0, 0.0]
  58:
    position: [-2.0, 0.0, 0.0]
  59:
    position: [-1.0, 0.0, 0.0]
  60:
    position: [0.0, 0.0, 0.0]
  61:
    position: [1.0, 0.0, 0.0]
  62:
    position: [2.0, 0.0, 0.0]
  63:
    position: [3.0, 0.0, 0.0]
  64:
    position: [4.0, 0.0, 0.0]
  65:
    position: [5.0, 0.0, 0.0]
  66:
    position: [-5.0, 1.0, 0.0]
  67:
    position: [-4.0, 1.0, 0.0]
  68:
    position: [-3.0, 1.0, 0.0]
  69:
    position: [-2.0, 1.0, 0.0]
  70:
    position: [-1.0, 1.0, 0.0]
  71:
    position: [0.0, 1.0, 0.0]
  72:
    position: [1.0, 1.0, 0.0]
  73:
    position: [2.0, 1.0, 0.0]
  74:
    position: [3.0, 1.0, 0.0]
  75:
    position: [4.0, 1.0, 0.0]
  76:
    position: [5.0, 1.0, 0.0]
  77:
    position: [-5.0, 2.0, 0.0]
  78:
    position: [-4.0, 2.0, 0.0]
  79:
    position: [-3.0, 2.0, 0.0]
  80:
    position: [-2.0, 2.0, 0.0]
  81:
    position: [-1.0, 2.0, 0.0]
  82:
    position: [0.0, 2.0, 0.0]
  83:
    position: [1.0, 2.0, 0.0]
  84:
    position: [2.0, 2.0, 0.0]
  85:
    position: [3.0, 2.0, 0.0]
  86:
    position: [4.0, 2.0, 0.0]
  87:
    position: [5.0, 2.0, 0.0]
  88:
    position: [-5.0, 3.0, 0.0]
  89:
    position: [-4.0, 3.0, 0.0]
  90:
    position: [-3.0, 3.0, 0.0]
  91:
    position: [-2.0, 3.0, 0.0]
  92:
    position: [-1.0, 3.0, 0.0]
  93:
    position: [0.0, 3.0, 0.0]
  94:
    position: [1.0, 3.0, 0.0]
  95:
    position: [2.0, 3.0, 0.0]
  96:
    position: [3.0, 3.0, 0.0]
  97:
    position: [4.0, 3.0, 0.0]
  98:
    position: [5.0, 3.0, 0.0]
  99:
    position: [-5.0, 4.0, 0.0]
  100:
    position: [-4.0, 4.0, 0.0]
  101:
    position: [-3.0, 4.0, 0.0]
  102:
    position: [-2.0, 4.0, 0.0]
  103:
    position: [-1.0, 4.0, 0.0]
  104:
    position: [0.0, 4.0, 0.0]
  105:
    position: [1.0, 4.0, 0.0]
  106:
    position: [2.0, 4.0, 0.0]
  107:
    position: [3.0, 4.0, 0.0]
  108:
    position: [4.0, 4.0, 0.0]
  109:
    position: [5.0, 4.0, 0.0]
  110:
    position: [-5.0, 5.0, 0.0]
  111:
    position: [-4.0, 5.0, 0.0]
  112:
    position: [-3.0, 5.0, 0.0]
  113:
    position: [-2.0, 5.0, 0.0]
  114:
    position: [-1.0, 5.0, 0.0]
  115:
    position: [0.0, 5.0, 0.0]
  116:
    position: [1.0, 5.0, 0.0]
  117:
    position: [2.0, 5.0, 0.0]
  118:
    position: [3.0, 5.0, 0.0]
  119:
    position: [4.0, 5.0, 0.0]
  120:
    position: [5.0, 5.0, 0.0]
