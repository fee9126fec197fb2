"""The algorithm names of ``fkdrl train --algo``, importable without torch or gymnasium (the
CLI builds its parser from them on a robot computer that has neither)."""

ALGOS = ("ddpg", "td3", "sac", "fk-ddpg", "fk-td3", "fk-sac", "fkg-ddpg", "fkg-td3", "fkg-sac")
"""Plain, FK-planning (``fk-``) and FK-gradient (``fkg-``) DDPG, TD3 and SAC."""
