"""saft-tiny's trainer: the embedded reward model's data (:mod:`~saft_warp.tiny.data`), captions
(:mod:`~saft_warp.tiny.captions`), training (:mod:`~saft_warp.tiny.trainer`) and zero-shot evaluation
(:mod:`~saft_warp.tiny.evaluate`). The model itself (architecture, weights file) is :mod:`saft_warp.vlm.tiny`;
the command line is ``python -m saft_warp.tiny``.
"""
