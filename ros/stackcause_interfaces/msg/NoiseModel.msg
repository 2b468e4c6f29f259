# Gaussian noise, as standard deviations along the table frame's axes: per block for the sensor noise Ws,
# on the executed placement for the actuation noise Wa.

float64 sigma_x_m
float64 sigma_y_m
float64 sigma_yaw_rad
