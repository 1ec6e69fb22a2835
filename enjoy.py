"""Roll out a model trained by train.py with rl-zoo3's enjoy command line, optionally recording an mp4 offscreen:

    python enjoy.py --algo spaars_sac --env hopper-medium -f logs --no-render -n 1000
    python enjoy.py --algo spaars_sac --env hopper-medium -f logs -n 1000 --record   # -> logs/spaars_sac/hopper-medium_1/videos/
    python enjoy.py --algo sac --env hopper-medium -f logs --video-folder videos/

Prints the mean return and the D4RL normalized score of the finished episodes.
"""

import sys

from sb3_spaars.recording import enjoy_main

if __name__ == "__main__":
    enjoy_main(sys.argv[1:])
