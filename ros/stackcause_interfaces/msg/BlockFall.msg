# One block's probability of falling (moving past the fall thresholds).

string name
float64 p_fell
