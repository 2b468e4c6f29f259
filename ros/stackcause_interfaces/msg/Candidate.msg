# One evaluated placement candidate, in the support block's own frame (its top face centre, its yaw).

float64 u_m
float64 v_m
float64 yaw_rad                  # relative to the support block
Probability stands               # P(stands | do(place here))
bool cleared                     # cleared the threshold
