"""ASAP-RL on the roundabout, end to end (paper Algorithm 1): ``python -m experiments.roundabout``.

The pipeline, presets, flags, outputs and ``--resume`` of ``experiments.highway`` on the
roundabout maps (``envs.make("roundabout")``); the ``--env.*`` flags are those of
``envs.junction.config.JunctionConfig`` and the ``--rule-expert.*`` flags those of
``envs.junction.expert.JunctionExpertConfig``. The default run directory is
``runs/roundabout-<preset>``.
"""

from __future__ import annotations

import sys

from experiments.highway import main

if __name__ == "__main__":
    sys.exit(main(scenario="roundabout"))
