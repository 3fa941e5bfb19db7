"""Training the DDPG controller (paper Algorithm algo:ddpg) on a scenario.

- :mod:`twin.training.loop`: :class:`TrainOptions`, :func:`train` (episodes, evaluations,
  checkpoints, resuming) and the episode seeds;
- :mod:`twin.training.rewards`: the rewards the agent learns from (Eq. reward_func, shaped by
  alpha_vol of Eq. SCORE or with hinges; :func:`learning_reward`, :func:`hinge_reward`);
- :mod:`twin.training.evaluation`: the noise-free policy and ``nominal`` on fixed episodes;
- :mod:`twin.training.outputs`: the log, the reward plot (paper Fig. att_train_res) and the
  file names.

The command line is ``python -m twin.train`` (:mod:`twin.train`); the files a run writes:
docs/training.md.
"""

from twin.training.evaluation import eval_seed, evaluate_policy, nominal_reference
from twin.training.loop import RUN_DEFAULTS, TrainOptions, episode_seed, train
from twin.training.outputs import (BEST_FILE, LOG_COLUMNS, LOG_FILE, PLOT_FILE, POLICY_FILE,
                                   STATE_DIR, default_out, moving_average, reward_plot)
from twin.training.rewards import HINGE_LOADING, HINGE_VM_PU, hinge_reward, learning_reward

__all__ = ["TrainOptions", "train", "episode_seed", "RUN_DEFAULTS", "evaluate_policy",
           "nominal_reference", "eval_seed", "learning_reward", "hinge_reward", "HINGE_LOADING",
           "HINGE_VM_PU", "moving_average", "reward_plot", "default_out", "LOG_COLUMNS",
           "POLICY_FILE", "BEST_FILE", "STATE_DIR", "LOG_FILE", "PLOT_FILE"]
