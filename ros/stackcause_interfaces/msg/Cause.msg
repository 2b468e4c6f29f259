# One explanation variable, ranked by the counterfactual analysis (docs/explain.md).

string variable                  # actuation, sensor, action or block:<name>
string label                     # the variable in words
float64 magnitude_m              # mean size of its abducted deviation from the contrast value, metres
Probability pn                   # probability of necessity
Probability ps                   # probability of sufficiency (p NaN when undefined)
Probability pns                  # probability of necessity and sufficiency
bool trivial                     # at its contrast value in every sample: PN = PNS = 0, PS undefined
