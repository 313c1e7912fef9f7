"""ASAP-RL on the intersection, end to end (paper Algorithm 1).

``python -m experiments.intersection`` runs the pipeline, presets, flags, outputs and
``--resume`` of ``experiments.highway`` on the intersection maps
(``envs.make("intersection")``); the ``--env.*`` flags are those of
``envs.junction.config.JunctionConfig`` and the ``--rule-expert.*`` flags those of
``envs.junction.expert.JunctionExpertConfig``. The default run directory is
``runs/intersection-<preset>``.
"""

from __future__ import annotations

import sys

from experiments.highway import main

if __name__ == "__main__":
    sys.exit(main(scenario="intersection"))
