"""The estimation methods by name, one line each: the single list that the command line,
the GUI and core.registration's registry (``registration.METHODS``) share. Kept apart from
the registry so that building the command line's parser imports no numerical library."""

from __future__ import annotations

SUMMARIES = {
    "ours": "multiatlas, then a statistical shape model of the shipped bodies fitted to the scan carries the PMI",
    "multiatlas": "every shipped body and both templates as annotated atlases, several starts each in the "
                  "patient frame, the best fits' points fused",
    "template": "one chest template, patient-frame init, flip rejection, robust scaled and affine fit",
    "atlas": "template, then the atlases started from its fit",
    "paper": "II-C as published: FPFH + FGR + ICP over a +-10 % template scale loop",
}
DEFAULT = "ours"


def help_text() -> str:
    """One help line for argparse (which formats %: escaped)."""
    return "; ".join(f"{name}: {line}" for name, line in SUMMARIES.items()).replace("%", "%%")
