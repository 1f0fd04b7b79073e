"""net1: 6 labels, trained on 873 clean (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean
    jaxpose train ~/.cache/jaxpose/datasets/clean-s1-seed0 --level 6 --max-train 873 --flip --out runs/net1

Tested on: clean, gaussian-1, gaussian-5, gaussian-10, uncentered-1, uncentered-2, uncentered-3.
Expected (paper): Type 1 bar chart: near-perfect on clean, accuracy falling with the noise level; the best of
net1..net4.
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net1"]
