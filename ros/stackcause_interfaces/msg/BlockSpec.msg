# A block without a pose: the next block to place (its pose is what the query chooses or explains).

string name "placed"
geometry_msgs/Vector3 size       # full extents along the block's own x, y, z axes, metres
float64 mass_kg
float64 friction 0.5
