# A Monte Carlo estimate of a probability with its 95% Wilson interval. p is NaN when undefined (no samples).

float64 p
float64 ci_low
float64 ci_high
uint32 samples
