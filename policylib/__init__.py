"""policylib: a library of LoRA-adapted PPO policies for one robot, served over Zenoh.

Heavy modules (torch, SB3, Meta-World) are imported lazily by the submodules that need
them, so ``import policylib`` stays cheap.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
