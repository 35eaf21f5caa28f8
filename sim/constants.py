"""evogym 2.0.0 physical constants (docs/physics.md §1), in the C++'s units: metres, seconds, kg."""

EMPTY, RIGID, SOFT, H_ACT, V_ACT, FIXED = 0, 1, 2, 3, 4, 5
ROBOT_CODES = (EMPTY, RIGID, SOFT, H_ACT, V_ACT)
ROBOT_SIZE = (5, 5)             # the robot's bounding box (rows, columns): every body pads to it

CELL = 0.1                      # voxel edge length
DIAG = (CELL * CELL + CELL * CELL) ** 0.5

K_RIGID = 300000000.0 / 3.5
K_RIGID_DIAG = K_RIGID / 2.0
K_ACT = 300000000.0 / 5
K_ACT_DIAG = K_ACT / 2.0
K_SOFT = 300000000.0 / 6
K_SOFT_DIAG = K_SOFT / 4.0

DT = 0.0001
SUBSTEPS = 30
GRAVITY = 110.0
DRAG = 0.1
K_GROUND = 2000000.0 * 7
K_CONTACT = 300000.0 * 7
C_DAMP = 140.0
BASE_OFFSET = 0.005
MU_D = 0.2
K_FRICTION = 150.0 * 8
ACT_RATE = 0.006                # rest-length convergence per substep
ACTION_LOW, ACTION_HIGH = 0.6, 1.6

EDGE_LIMIT = 0.25               # Jacobi projection: +-25 % of L0
EDGE_GAIN = 0.8
RIGID_LIMIT = 0.03              # Gauss-Seidel pass on RIGID side edges: +-3 %
RIGID_GAIN = 0.5
RIGID_HI = 1 + RIGID_LIMIT      # evaluated in double exactly as the C++ does
RIGID_LO = 1 - RIGID_LIMIT
EDGE_HI = 1 + EDGE_LIMIT
EDGE_LO = 1 - EDGE_LIMIT
