"""shieldkit: learned decentralized safety shields for cooperative multi-agent RL.

The method of "Learned Shields for Multi-Agent Reinforcement Learning": per-agent safety
functions F_i, the Individual-Global-Safe mixing F = max(D, min_i F_i), and a MAPPO trainer
adapted to a shield that changes while it learns; plus exhaustive, z3 and sampled checks of
the learned shield (``shieldkit.verify``).
"""

__version__ = "0.1.0"
