"""Published BotanicGarden numbers (median RPE %, from ../shared/reference/botanicgarden.md) as data.

Used by `forest-slam leaderboard` and `forest-slam ablate` to print the published rows beside ours
when a bag is one of the real sequences (its name contains e.g. `1018-00`). `None` = "failed".
"""

from __future__ import annotations

import re

# sequence -> (pairs, length m, RPE segment m)
SEQUENCES: dict[str, tuple[int, float, float]] = {
    "1005-00": (5645, 601.6, 100.0),
    "1005-01": (4325, 479.7, 100.0),
    "1005-07": (5183, 591.0, 100.0),
    "1006-01": (6976, 765.8, 100.0),
    "1008-03": (5980, 750.1, 100.0),
    "1018-00": (963, 115.2, 20.0),
    "1018-13": (1598, 201.2, 20.0),
}

# system -> sequence -> median RPE % (None: the system failed on that sequence)
LEADERBOARD_RPE_MEDIAN_PCT: dict[str, dict[str, float | None]] = {
    "Forest SLAM stereo (SP+SG, odometry only)": {
        "1005-00": 12.453, "1005-01": 2.680, "1005-07": 9.115, "1006-01": 0.770,
        "1008-03": 5.165, "1018-00": 0.823, "1018-13": 2.022},
    "Forest SLAM mono": {
        "1005-00": 27.797, "1005-01": 8.680, "1005-07": 19.221, "1006-01": 15.941,
        "1008-03": 5.089, "1018-00": 5.823, "1018-13": 4.991},
    "ORB-SLAM3 stereo": {
        "1005-00": None, "1005-01": 5.586, "1005-07": None, "1006-01": 4.143,
        "1008-03": 4.148, "1018-00": 5.220, "1018-13": 5.303},
    "ORB-SLAM3 stereo-inertial": {
        "1005-00": 4.386, "1005-01": 4.808, "1005-07": 4.771, "1006-01": 3.733,
        "1008-03": 3.853, "1018-00": 4.118, "1018-13": 4.238},
    "VINS-Mono": {
        "1005-00": 3.403, "1005-01": 2.383, "1005-07": 3.694, "1006-01": 3.101,
        "1008-03": 3.475, "1018-00": 3.859, "1018-13": 5.588},
}

# the averages as published (ORB-SLAM3 stereo's is the reported one, over the sequences it ran)
LEADERBOARD_AVERAGE_PCT: dict[str, float] = {
    "Forest SLAM stereo (SP+SG, odometry only)": 4.718,
    "Forest SLAM mono": 12.506,
    "ORB-SLAM3 stereo": 4.880,
    "ORB-SLAM3 stereo-inertial": 4.272,
    "VINS-Mono": 3.643,
}

# The original's blur ablation on 1018-00, stereo: features -> blur kernel K -> median RPE %
ABLATION_SEQUENCE = "1018-00"
ABLATION_RPE_MEDIAN_PCT: dict[str, dict[int, float]] = {
    "orb+bf": {0: 3.304, 10: 17.984, 20: 58.302},
    "superpoint+superglue": {0: 0.823, 10: 1.740, 20: 1.741},
}

_SEQ_RE = re.compile(r"(\d{4})[-_](\d{2})")


def match_sequence(name: str) -> str | None:
    """The public sequence a bag or folder name refers to (`.../BotanicGarden_1018_00.bag` ->
    `1018-00`), or None when it is none of the seven."""
    for m in _SEQ_RE.finditer(str(name)):
        seq = f"{m.group(1)}-{m.group(2)}"
        if seq in SEQUENCES:
            return seq
    return None
