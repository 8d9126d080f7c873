"""Compressing a trained checkpoint into a smaller one that ``plop-export`` takes as usual.

    channels.py  structured channel pruning: the channel groups per backbone, their importance, the
                 narrower PLOPConfig and its sliced weights (:func:`~.channels.prune_channels`)
    distill.py   bounded fine-tuning of the pruned model, distilled from the unpruned one
    pipeline.py  prune, fine-tune, refit the mixture weights, write the checkpoint (:func:`compress`)
    cli.py       ``plop-compress``
"""

from .pipeline import compress

__all__ = ["compress"]
