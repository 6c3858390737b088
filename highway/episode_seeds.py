"""The fixed test episodes (SPEC §4) and the rule that keeps training seeds apart from them.

An episode is fully determined by its seed (highway/scenario.generate_training_scenario).
The 100 test seeds are TEST_SEED_BASE .. TEST_SEED_BASE+99;
training seeds are drawn from [0, TRAINING_SEED_LIMIT) = [0, 1_000_000), so the two sets
are disjoint: no test episode is ever used in training.
"""
from __future__ import annotations

TEST_SEED_BASE: int = 1_000_000
N_TEST_EPISODES: int = 100
TEST_SEEDS: tuple[int, ...] = tuple(range(TEST_SEED_BASE, TEST_SEED_BASE + N_TEST_EPISODES))
TRAINING_SEED_LIMIT: int = TEST_SEED_BASE   # training seeds are in [0, TRAINING_SEED_LIMIT)


def is_training_seed(seed: int) -> bool:
    return 0 <= int(seed) < TRAINING_SEED_LIMIT


def check_training_seed(seed: int) -> int:
    """Return `seed` if it may be used for training, else raise ValueError naming it."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not is_training_seed(seed):
        raise ValueError(f"training seed must be an int in [0, {TRAINING_SEED_LIMIT}), got {seed!r} "
                         f"(seeds >= {TRAINING_SEED_LIMIT} are reserved for test episodes)")
    return seed
