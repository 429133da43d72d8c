"""An evaluation whose episodes outlast the time limit it steps for (reachable with ``--eval-objects``
above ``objects_final``: the env's ``max_episode_length`` is that of the final count) counts no
episode for a world that never finished: neither the periodic table nor train.evaluate's strata."""

from __future__ import annotations

import numpy as np
import torch

from bimanual_newton.toy import ToyConfig, ToyEnv
from train.evaluation.rounds import first_episodes, stratum_table
from train.evaluation.strata import Counts


def still(obs):
    return torch.zeros(obs.tokens.shape[0], 8)  # idle: no world succeeds, each truncates after 10 idle steps


def test_worlds_that_never_finished_count_nothing():
    env = ToyEnv(16, "cpu", ToyConfig(num_objects=1))
    env.max_episode_length = 4  # fewer steps than any idle episode lasts
    short = first_episodes(env, still, check_every=0)
    assert not short.finished.any() and short.steps == 4
    assert stratum_table(short, env.max_objects)[..., 1].sum() == 0
    counts = Counts.zeros(env.max_objects)
    counts.add(short)
    assert counts.episodes.sum() == 0 and counts.episode_steps == 0
    env.max_episode_length = 40  # long enough: every world's first episode counts, once
    full = first_episodes(env, still, check_every=0)
    assert bool(full.finished.all())
    assert stratum_table(full, env.max_objects)[..., 1].sum() == 16
    counts.add(full)
    assert counts.episodes.sum() == 16 and np.all(counts.successes == 0)
