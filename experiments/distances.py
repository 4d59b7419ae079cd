"""Paper Fig. 2-3: distances of prior samples and posterior reconstructions to the originals.

python experiments/distances.py [--quick] [--out experiments/out]
(the same as: guided-jax experiment distances [--quick])
"""

import sys

from guided_jax.experiments.script import main

if __name__ == "__main__":
    sys.exit(main("distances"))
