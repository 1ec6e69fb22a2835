"""Train with rl-zoo3's command line on this package's tasks and algorithms, e.g.

    python train.py --algo spaars_sac --env hopper-medium
    python train.py --algo sac --env hopper-medium -n 20000 --no-progress

Every rl-zoo3 flag works; the progress bar is on unless ``--no-progress`` is given, and ``hyperparams/<algo>.yml``
is the default ``--conf-file``.
"""

import sys

from rl_zoo3.train import train

from sb3_spaars.zoo import check_train_argv, with_default_conf_file, with_progress_bar

if __name__ == "__main__":
    check_train_argv(sys.argv[1:])
    sys.argv = [sys.argv[0], *with_progress_bar(with_default_conf_file(sys.argv[1:]))]
    train()
