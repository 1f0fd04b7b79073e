"""net4: 6 labels, trained on 436 clean (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean
    jaxpose train ~/.cache/jaxpose/datasets/clean-s1-seed0 --level 6 --max-train 436 --flip --out runs/net4

Tested on: clean, gaussian-1, gaussian-5, gaussian-10, uncentered-1, uncentered-2, uncentered-3.
Expected (paper): Type 1: the lowest of net1..net4 (fewest training images).
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net4"]
