"""The lab: what reproduces the paper, never imported by the product.

`world/` (procedural scenes, renderer, the evaluation protocol), `bench/` (methods, metrics,
intervals, runs, tables, figures), `navigation/` (the paper's policy) and the training glue
that needs rendered scenes (`open_set`, `posenet_maps`, `disloc_vocabulary`, `nfov`,
`command_line`, `demo`).
"""
