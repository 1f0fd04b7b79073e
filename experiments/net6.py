"""net6: 18 labels, trained on 2619 clean-18 (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean-18
    jaxpose train ~/.cache/jaxpose/datasets/clean-18-s1-seed0 --level 18 --max-train 2619 --out runs/net6

Tested on: clean-18.
Expected (paper): accuracy 99.4 % on the clean-18 test split; t-SNE clusters by range.
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net6"]
