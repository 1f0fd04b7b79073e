"""net7: 648 labels, trained on all clean-648 (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean-648
    jaxpose train ~/.cache/jaxpose/datasets/clean-648-s1-seed0 --level 648 --out runs/net7

Tested on: clean-648, imitation-25.
Expected (paper): clean-648 test: mean E_R 22.91 deg, mean E_T 0.53 m, accuracy 83.3 %.
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net7"]
