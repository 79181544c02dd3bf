"""MM-Fi: read the released dataset layout, write the simulator's data in it, federate it.

Layout (MM-Fi's release and its official toolbox, ``mmfi_lib/mmfi.py``)::

    ROOT/E01/S01/A01/{lidar,mmwave,wifi-csi,depth,rgb,infra1,infra2}/frame001.ext
    ROOT/E01/S01/A01/ground_truth.npy          # (297, 17, 3) joint positions, metres

- ``lidar/frameNNN.bin``: raw float64, reshaped ``(-1, 3)``; ``mmwave/frameNNN.bin``: raw
  float64 ``(-1, 5)`` (x, y, z, doppler, intensity); ``wifi-csi/frameNNN.mat``: key
  ``CSIamp`` ``(3, 114, 10)`` (antennas x subcarriers x packets); ``depth/frameNNN.png``:
  16-bit, millimetres; ``rgb|infra1|infra2/frameNNN.npy``: ``(17, 2)`` keypoints.
- Subjects belong to scenes by number: S01-S10 in E01, S11-S20 in E02, S21-S30 in E03,
  S31-S40 in E04. A sequence (one subject doing one action) has 297 frames.
- Protocols select actions: protocol1 the 14 daily ones, protocol2 the 13 rehabilitation
  ones, protocol3 all 27; an action's label is its position in the protocol's list.
- Splits (train / validation): ``random`` draws, for the k-th action of the protocol, a
  permutation of the 40 subjects from the legacy numpy generator seeded ``seed + k`` and
  trains on the first 80 % (the toolbox's per-action seeding, so the same seed gives the
  same membership); ``cross-subject`` validates on S05, S10, ..., S40; ``cross-scene``
  validates on E04 (S31-S40); ``manual`` reads subjects and actions from a TOML file.
- Flaws, handled as the toolbox does and counted: a frame whose file is zero bytes in any
  requested modality is skipped; in ``CSIamp`` inf becomes NaN and a NaN takes the mean of
  its packet (the ``[:, :, p]`` slice), then the frame is min-max normalized. A missing
  modality folder, a missing or unreadable file is reported with its path and its
  frames are skipped (the toolbox would stop there).

The reader is lazy: listing the tree reads directories only, a client reads only its own
frames, and ground truths are kept in a small LRU cache. :func:`load_client_data` and
:func:`load_global_test` give the Flower layer MM-Fi partitions with the simulator's
client types (:mod:`umeda_flwr.data.partition`). :func:`export_simulation` writes the
simulator's people, moving continuously through 297-frame sequences, in this layout.
"""

from umeda_flwr.data.mmfi.export import (
    ACTION_MOTIONS,
    export_plan,
    export_simulation,
    simulate_sequence,
    write_sequence,
)
from umeda_flwr.data.mmfi.federation import (
    MMFiClientProfile,
    client_items,
    load_client_data,
    load_global_test,
)
from umeda_flwr.data.mmfi.layout import (
    ALL_ACTIONS,
    ALL_MODALITIES,
    ALL_SUBJECTS,
    FRAMES_PER_SEQUENCE,
    PROTOCOL_ACTIONS,
    MMFiReader,
    NotMMFiTreeError,
    ReadReport,
    SequenceKey,
    action_label,
    inspect_tree,
    list_sequences,
    min_max,
    num_actions,
    read_split_file,
    repair_csi,
    scene_of,
    split_forms,
)

__all__ = [
    "ACTION_MOTIONS",
    "ALL_ACTIONS",
    "ALL_MODALITIES",
    "ALL_SUBJECTS",
    "FRAMES_PER_SEQUENCE",
    "MMFiClientProfile",
    "MMFiReader",
    "NotMMFiTreeError",
    "PROTOCOL_ACTIONS",
    "ReadReport",
    "SequenceKey",
    "action_label",
    "client_items",
    "export_plan",
    "export_simulation",
    "inspect_tree",
    "list_sequences",
    "load_client_data",
    "load_global_test",
    "min_max",
    "num_actions",
    "read_split_file",
    "repair_csi",
    "scene_of",
    "simulate_sequence",
    "split_forms",
    "write_sequence",
]
