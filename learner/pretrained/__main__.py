"""``python -m learner.pretrained RUN MODEL [--checkpoint FILE]``: make a shipped policy from a run."""

from learner.pretrained import main

raise SystemExit(main())
