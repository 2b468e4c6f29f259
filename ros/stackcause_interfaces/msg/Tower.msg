# An observed tower (the observation z0): blocks listed bottom to top.
# header.frame_id names the frame of every block pose; the stackcause ROS shell needs a transform from it
# to its table frame (z up, the table top at z = 0), and refuses a frame it has none for, naming it.

std_msgs/Header header
Block[] blocks
