"""The contracts every layer shares, importing nothing else of the project.

`fields` (the batch contract: field names, shapes, sources), `schema` (episodes, the unified
37-dim action/state slots, embodiments), `masks` (which source supervises what), `canvas`
(the multi-view latent canvas, normalisation and text padding that training and deployment
share), `errors` (CLI error reporting), `stats` (numpy-only statistics of scoring and of the
simulator evaluation) and `video_io` (MP4 read/write).
"""
