"""`python -m jaxvox.render RUN [--robot GEN/ID] [--out FILE.gif]`: a trained robot of a run
folder as a GIF (`jaxvox.viz.replay.main`). Frames of a world: `jaxvox.envs.draw`."""
import sys

from jaxvox.viz.replay import main

if __name__ == "__main__":
    sys.exit(main())
