"""Robot learning as CortexBench measures it: behaviour cloning on a frozen encoder's [CLS] in MetaWorld.

``env`` wraps a MetaWorld v3 task with CortexBench's ``top_cap2`` camera (or a random one) and fast
headless rendering, ``demos`` records and caches scripted-policy demonstrations, ``sources`` are what
the policy sees (a frozen encoder, or the proprio-only and oracle-state controls), ``policy`` is the
fused-history MLP, ``rollout`` runs it (episodes side by side, each stopped at its first success),
``seed_run`` trains and evaluates one (column, task, seed), ``probe`` runs them all (paired, on worker
processes), ``plan`` projects a run's time and half-width before it starts, ``stats`` is the paired
bootstrap, ``report`` writes the tables and figures, ``state_probe`` reads positions out of the
features with a ridge, and ``davis_export`` writes rendered rollouts with true object masks in the
DAVIS 2017 layout.

Nothing here imports metaworld or mujoco at import time: they come with the ``robot`` extra
(``pip install 'rsp-zoo[robot]'``) and are imported when a function needs them.
"""

from rsp_zoo.envs._deps import use_gl_backend

# MuJoCo reads MUJOCO_GL once, at its first import: chosen here (the platform's off-screen backend,
# unless the user set one) before any robot module, or a caller, imports it.
use_gl_backend()
