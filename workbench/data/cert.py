"""Short, stable ids of the certification cycles shipped in the fastsim wheel.

Every command that takes ``--cycle`` accepts these ids; :func:`workbench.data.load_cycle` resolves them
from the ``cert`` dataset whatever dataset is asked for.
"""

from __future__ import annotations

CERT_DATASET = "cert"

# file stem in the wheel -> cycle id
CERT_FILE_IDS: dict[str, str] = {
    "udds": "udds",
    "hwfet": "hwfet",
    "us06": "us06",
    "wltc_3a": "wltc3a",
    "wltc_3b": "wltc3b",
    "wltc_low_3": "wltc3_low",
    "wltc_medium_3a": "wltc3a_medium",
    "wltc_medium_3b": "wltc3b_medium",
    "wltc_high_3a": "wltc3a_high",
    "wltc_high_3b": "wltc3b_high",
    "wltc_extrahigh_3": "wltc3_extrahigh",
    "wltc_city_3a": "wltc3a_city",
    "wltc_city_3b": "wltc3b_city",
}

CERT_IDS: frozenset[str] = frozenset(CERT_FILE_IDS.values())
