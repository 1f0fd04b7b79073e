"""The paper's experiments: the eight networks and the scales they run at, ``jaxpose reproduce`` (datasets,
training, Type 1 and Type 2 evaluation), its Markdown report and its figures.

Install with ``pip install 'jaxpose[paper]'``.
"""
