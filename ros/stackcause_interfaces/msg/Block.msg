# One block of an observed tower: a cuboid resting on the table or on other blocks.
# SI units. The pose is in the frame named by the enclosing Tower's header.frame_id.

string name                      # unique within the tower
geometry_msgs/Pose pose          # the block's centre and orientation
geometry_msgs/Vector3 size       # full extents along the block's own x, y, z axes, metres
float64 mass_kg
float64 friction 0.5             # sliding friction coefficient
