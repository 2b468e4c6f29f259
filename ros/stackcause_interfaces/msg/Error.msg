# Why a request failed: the query API's error (docs/api.md). An empty code means no error.

string code                      # e.g. invalid_input, invalid_tower, limit_exceeded, unknown_frame, malformed, cancelled
string message                   # what is wrong, with the value and the limit
string field                     # the request field it is about, e.g. tower.blocks[2].mass_kg
