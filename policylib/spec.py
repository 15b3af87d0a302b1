"""Network and task constants shared by every room of policylib.

These are the shapes of Meta-World v3 and of the paper's policy network. Code elsewhere
names them from here instead of writing ``39``, ``4`` or ``400`` again; the Meta-World v3
task names are here too, so the serving side checks task names without Meta-World. This
module imports nothing but the standard library (not even NumPy), so every layer may use it.
"""

from __future__ import annotations

#: Observation size shared by all Meta-World v3 tasks.
OBS_DIM = 39
#: Action size of Meta-World's arm: a delta position (3) and the gripper (1).
ACT_DIM = 4
#: Steps per Meta-World episode (the environments' own ``max_path_length``).
EPISODE_STEPS = 500
#: Episodes of one evaluation: the task's 50 goals, once each.
EVAL_EPISODES = 50
#: Success rate that ends a training run (early stopping) and admits an adapter to the library.
SUCCESS_THRESHOLD = 0.98

#: The 50 Meta-World v3 task names, sorted (``metaworld.ALL_V3_ENVIRONMENTS``, without importing
#: Meta-World: the serving side checks task names with it).
METAWORLD_V3_TASKS: tuple[str, ...] = tuple(
    """
    assembly-v3 basketball-v3 bin-picking-v3 box-close-v3 button-press-topdown-v3 button-press-topdown-wall-v3
    button-press-v3 button-press-wall-v3 coffee-button-v3 coffee-pull-v3 coffee-push-v3 dial-turn-v3
    disassemble-v3 door-close-v3 door-lock-v3 door-open-v3 door-unlock-v3 drawer-close-v3 drawer-open-v3
    faucet-close-v3 faucet-open-v3 hammer-v3 hand-insert-v3 handle-press-side-v3 handle-press-v3
    handle-pull-side-v3 handle-pull-v3 lever-pull-v3 peg-insert-side-v3 peg-unplug-side-v3 pick-out-of-hole-v3
    pick-place-v3 pick-place-wall-v3 plate-slide-back-side-v3 plate-slide-back-v3 plate-slide-side-v3
    plate-slide-v3 push-back-v3 push-v3 push-wall-v3 reach-v3 reach-wall-v3 shelf-place-v3 soccer-v3 stick-pull-v3
    stick-push-v3 sweep-into-v3 sweep-v3 window-close-v3 window-open-v3
    """.split()
)

#: Width of each hidden layer of the paper's actor and critic MLPs.
HIDDEN = 400
#: Hidden layers of the paper's actor (``pi``) and critic (``vf``) MLPs.
NET_ARCH: tuple[int, ...] = (HIDDEN, HIDDEN, HIDDEN)
#: Default hidden activation (SB3's default for PPO).
ACTIVATION = "tanh"
#: Activations the policy network may use.
ACTIVATIONS: tuple[str, ...] = ("tanh", "relu")

#: The paper's LoRA targets: the six hidden Linear layers of the actor and critic MLPs.
PAPER_LORA_TARGETS: tuple[str, ...] = tuple(
    f"mlp_extractor.{net}.{i}" for net in ("policy_net", "value_net") for i in (0, 2, 4)
)
#: The heads; add them to the targets to adapt them too.
HEAD_TARGETS: tuple[str, ...] = ("action_net", "value_net")
#: Module-name prefixes that belong to the critic (dropped by actor-only adapters).
CRITIC_PREFIXES: tuple[str, ...] = ("mlp_extractor.value_net", "value_net")

#: LoRA ranks the shipped tooling trains and the paper studies.
PAPER_RANKS: tuple[int, ...] = (1, 2, 4, 8, 12)


def is_critic(name: str) -> bool:
    """Whether a parameter or module name belongs to the critic."""
    return any(name == p or name.startswith(p + ".") for p in CRITIC_PREFIXES)


#: The robot id a server, a client and every command use when none is given (the ``<robot>``
#: chunk of ``policylib/<robot>/...``).
DEFAULT_ROBOT = "robot0"
