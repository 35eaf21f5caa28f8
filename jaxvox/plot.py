"""`python -m jaxvox.plot RUN [RUN ...] --out FILE.png`: best fitness vs robots trained of run
folders (`jaxvox.viz.plot.main`)."""
import sys

from jaxvox.viz.plot import main

if __name__ == "__main__":
    sys.exit(main())
