# An observed position of a named block, in the frame of the request's tower.

string name
geometry_msgs/Point position
