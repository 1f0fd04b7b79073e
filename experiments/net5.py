"""net5: 6 labels, trained on 873 clean + 436 gaussian-1 (the paper's Table "Description of the eight networks").

Run it with all the others (datasets, training, evaluation, report):

    jaxpose reproduce --scale paper --out results/paper

or alone:

    jaxpose synth clean && jaxpose synth gaussian-1
    jaxpose train ~/.cache/jaxpose/datasets/clean-s1-seed0 ~/.cache/jaxpose/datasets/gaussian-1-s1-seed0 \
        --level 6 \
        --max-train 873 436 \
        --flip \
        --out runs/net5

Tested on: clean, gaussian-1, gaussian-5, gaussian-10, uncentered-1, uncentered-2, uncentered-3.
Expected (paper): Type 1: holds up best on the gaussian sets (trained with some noise).
"""

from jaxpose.paper.nets import NETS

CONFIG = NETS["net5"]
