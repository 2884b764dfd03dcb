"""Defaults of a transfer run, light enough for the command line to import."""

from __future__ import annotations

#: The scenes the figures are reported on. No change was chosen on them: changes are
#: compared on ``TUNING_SEED`` (whose first 60 single and 30 clutter scenes chose every
#: change up to the run that split the two), so that the reported figures do not carry
#: the tuning's luck.
DEFAULT_SEED = 2031
TUNING_SEED = 2029
#: Scenes per kind of a default run: with 150 a success rate has a 95 % interval of
#: about +-7 points (with 60, +-12).
DEFAULT_SINGLE_SCENES = 150
DEFAULT_CLUTTER_SCENES = 60
