"""net8: 3000 labels, trained on all clean-3k (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean-3k
    jaxpose train ~/.cache/jaxpose/datasets/clean-3k-s1-seed0 --level 3000 --out runs/net8

Tested on: clean-3k, imitation-25.
Expected (paper): clean-3k test: mean E_R 11.94 deg, mean E_T 0.12 m, accuracy 35 %; imitation-25: 30.75 deg,
1.12 m (high confidence: 14.35 deg, 0.83 m, 68 % available).
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net8"]
