"""The names the ServerApp's strategies and the ClientApp agree on, in one place.

A message's type routes it to a ClientApp function (``train``, ``train.scaffold``, ...); its
records and config keys carry the payload; an error reply's code says why a client refused.
Both sides import these names, so neither imports the other.
"""

from __future__ import annotations

# Routed actions: a message of type "<train|evaluate>.<action>" reaches the ClientApp
# function registered with that action (flwr's `@app.train("<action>")`).
SCAFFOLD = "scaffold"
LOCAL = "local"
CENTRALIZED = "centralized"

# Records of a train reply beside Flower's "arrays" and "metrics": the keys the client
# trained (with its partition id and sensor profile), and SCAFFOLD's control variates.
TRAINED_RECORD = "trained"
CLIENT_RECORD = "client"
SCAFFOLD_C = "scaffold-c"
SCAFFOLD_DELTA_C = "scaffold-delta-c"

# Records of a train message beside "arrays" and "config" when the reply is not the whole
# state (umeda_flwr/upload.py): the keys to send back and the kernels sent as spectral
# coefficients (a ConfigRecord), and the bases to compress them with (an ArrayRecord).
UPLOAD_RECORD = "upload"
UPLOAD_BASES = "upload-bases"

# Train config keys the server sends.
SERVER_ROUND = "server-round"
PROXIMAL_MU = "proximal-mu"
UNION_STEPS = "union-steps"
# Each partition's releases recorded before a resume (list indexed by partition id).
PRIOR_RELEASES = "privacy-prior-releases"
# How many clients a round's noise on the sum is shared by (privacy.mechanism 'distributed').
SUM_CLIENTS = "privacy-sum-clients"
# How many replies each earlier round aggregated (index i is round i + 1; 0 unknown), so a
# node's ledger records the weaker noise on the sum when fewer replied than were asked.
SUM_REPLIED = "privacy-sum-replied"
# The run a release belongs to in a node's ledger: the run folder's name, which a resumed
# run keeps (its Flower run ID is new).
LEDGER_RUN = "privacy-ledger-run"

# Metric prefix of a local model's scores on the global held-out set.
GLOBAL_PREFIX = "global-"

# The partition query (umeda_flwr/sampling.py): its message group and the reply's record.
QUERY_GROUP = "partition-ids"
PARTITION_RECORD = "partition"

# Error codes of a refused reply.
BUDGET_EXHAUSTED = 9001
DATA_UNUSABLE = 9002
POLICY_REFUSED = 9003  # the node's privacy policy refuses what the run asks (names the key)
PRIVATE_ROUTE = 9004  # a route DP does not cover, refused under privacy.mechanism
