"""net8-15000: 15000 labels, trained on all clean-3k (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean-3k
    jaxpose train ~/.cache/jaxpose/datasets/clean-3k-s1-seed0 --level 15000 --out runs/net8-15000

Tested on: clean-3k, imitation-25.
Expected (paper): the paper's 3000-label row read literally (15000 labels); same targets as net8.
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net8-15000"]
