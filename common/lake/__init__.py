"""The lake: the environment (``env``: ``LakeEnv``, ``LakeBatch``, ``LakeState``), the fleet's compiled step
and the greedy rule (``fleet``), the uncertainty models (``gp``), the maps (``maps``) and the observation
(``obs``). It imports nothing of the protocol, the runtime or the roles, nor zenoh or rerun.
``parallel.LakeParallelEnv`` is the lake as a PettingZoo ``ParallelEnv`` (one agent per boat)."""
