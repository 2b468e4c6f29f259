# One worker of the farm.

string id
string backend
uint32 capacity
uint32 jobs_in_flight
uint64 jobs_done
uint64 rollouts_done
bool quarantined
