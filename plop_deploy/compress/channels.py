"""Structured channel pruning of a trained PLOP: fewer channels in the image encoder, its code and the
segmentation decoder, as an ordinary, narrower :class:`PLOPConfig` plus sliced weights.

A *channel group* is a set of channels that must be kept or removed together: the output channels of
one convolution (with its batch norm) and the matching inputs of every layer that reads them. Residual
streams make one group of every producer that adds into the stream (ResNet shortcuts and second
convolutions, MobileNetV2 projections); concatenations make a consumer read several groups at offsets
(the U-Net decoder's [upsampled, skip] input); the flatten into an FC code makes a consumer read
``h * w`` columns per channel (``block``). The groups are written down per backbone below, so the
graph is valid by construction, and :func:`prune_channels` proves it by loading the sliced weights
strictly into ``PLOP(narrower config)``.

Importance of a channel: the L1 norm of its filter as the network computes it (folded with the batch
norm's scale, |gamma| / sqrt(var + eps), where one follows), divided by the layer's mean so the
producers of a residual group weigh alike, summed over the group's producers. Every group sharing
a config width keeps the same count (the config has one width per stage); each keeps its own
strongest channels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from plop_runtime.config import PLOPConfig
from plop_runtime.errors import PlopError

from ..model import PLOP, BasicBlock, ConvBN, InvertedResidual


class PruneChannelsError(PlopError):
    """A channel-pruning request that cannot be met (ratio out of range, an unsupported model)."""


@dataclass(frozen=True)
class Member:
    """One module's side of a channel group: ``out`` (its output channels; conv/BN/ConvBN) or ``in``
    (its input channels; conv/ConvBN/Linear), the group's channels starting at input ``offset`` and
    ``block`` inputs per channel."""

    path: str
    side: str
    offset: int = 0
    block: int = 1


@dataclass
class Group:
    name: str
    size: int
    members: list[Member] = field(default_factory=list)


def _out(path: str) -> Member:
    return Member(path, "out")


def _in(path: str, offset: int = 0, block: int = 1) -> Member:
    return Member(path, "in", offset, block)


def _stage_readers(model: PLOP, stage: int) -> list[Member]:
    """The layers outside the encoder that read image-encoder stage ``stage``'s output."""
    cfg = model.config
    if stage == 4:
        return [_in("image_code.reduce"), _in("seg_decoder.blocks.0.0")]
    block = 3 - stage  # decoder block whose input is [upsampled, skip of this stage]
    first = model.seg_decoder.blocks[block][0]
    return [_in(f"seg_decoder.blocks.{block}.0", offset=first.in_channels - cfg.image_widths[stage])]


def _vgg_groups(model: PLOP) -> list[Group]:
    groups = []
    stages = model.image_encoder.stages
    for i, stage in enumerate(stages):
        convs = [j for j, m in enumerate(stage) if isinstance(m, nn.Conv2d)]
        for n, j in enumerate(convs):
            g = Group(f"image.{i}.{n}", stage[j].out_channels, [_out(f"image_encoder.stages.{i}.{j}")])
            if n + 1 < len(convs):
                g.members.append(_in(f"image_encoder.stages.{i}.{convs[n + 1]}"))
            else:
                if i + 1 < len(stages):
                    g.members.append(_in(f"image_encoder.stages.{i + 1}.0"))
                g.members += _stage_readers(model, i)
            groups.append(g)
    return groups


def _stream_readers(block: nn.Module, path: str) -> list[Member]:
    """Layers of a residual block that read its input."""
    if isinstance(block, BasicBlock):
        return [_in(f"{path}.conv1")] + ([_in(f"{path}.shortcut")] if block.shortcut is not None else [])
    if isinstance(block, InvertedResidual):
        return [_in(f"{path}.expand")]
    if isinstance(block, ConvBN):
        return [_in(path)]
    raise PruneChannelsError(f"no channel rule for {type(block).__name__} at {path}")


def _stream_writers(block: nn.Module, path: str) -> list[Member]:
    """Layers of a block whose outputs form (or add into) its output."""
    if isinstance(block, BasicBlock):
        return [_out(f"{path}.conv2")] + ([_out(f"{path}.shortcut")] if block.shortcut is not None else [])
    if isinstance(block, InvertedResidual):
        return [_out(f"{path}.project")]
    if isinstance(block, ConvBN):
        return [_out(path)]
    raise PruneChannelsError(f"no channel rule for {type(block).__name__} at {path}")


def _internal_groups(block: nn.Module, path: str, name: str) -> list[Group]:
    if isinstance(block, BasicBlock):
        return [Group(f"{name}.mid", block.conv1[0].out_channels, [_out(f"{path}.conv1"), _in(f"{path}.conv2")])]
    if isinstance(block, InvertedResidual):
        # The depthwise convolution keeps its channels: it is a producer of the hidden group only.
        return [Group(f"{name}.hidden", block.expand[0].out_channels,
                      [_out(f"{path}.expand"), _out(f"{path}.depthwise"), _in(f"{path}.project")])]
    return []


def _residual_groups(model: PLOP) -> list[Group]:
    """ResNet and MobileNetV2: a new stream group where a block changes the shape (or does not add
    its input), the blocks that add into the stream join it."""
    groups: list[Group] = []
    stream: Group | None = None
    for i, stage in enumerate(model.image_encoder.stages):
        for j, block in enumerate(stage):
            path = f"image_encoder.stages.{i}.{j}"
            adds = (isinstance(block, BasicBlock) and block.shortcut is None) or \
                   (isinstance(block, InvertedResidual) and block.residual)
            readers = _stream_readers(block, path)
            if stream is not None:
                stream.members += readers
            groups += _internal_groups(block, path, f"image.{i}.{j}")
            if adds:
                assert stream is not None
                stream.members += _stream_writers(block, path)
            else:
                first = _stream_writers(block, path)
                module = model.get_submodule(first[0].path)
                stream = Group(f"image.{i}.{j}", module[0].out_channels, first)
                groups.append(stream)
        assert stream is not None
        if i + 1 < len(model.image_encoder.stages):
            # The next stage's first block changes the shape: it reads this stream and starts its own.
            next_first = model.image_encoder.stages[i + 1][0]
            stream.members += _stream_readers(next_first, f"image_encoder.stages.{i + 1}.0")
        stream.members += _stage_readers(model, i)
        stream = None if i + 1 < len(model.image_encoder.stages) else stream
    return groups


def _dedupe(groups: list[Group]) -> list[Group]:
    for g in groups:
        seen, kept = set(), []
        for m in g.members:
            if m not in seen:
                seen.add(m)
                kept.append(m)
        g.members = kept
    return groups


def channel_groups(model: PLOP) -> list[Group]:
    """Every prunable channel group of ``model`` (the image encoder, image code and segmentation decoder)."""
    cfg = model.config
    if cfg.image_backbone == "vgg16":
        groups = _vgg_groups(model)
    else:
        groups = _residual_groups(model)
    h, w = cfg.image_stage_sizes[-1]
    groups.append(Group("image_code", cfg.image_code_channels,
                        [_out("image_code.reduce"), _in("image_code.fc", block=h * w)]))
    blocks = model.seg_decoder.blocks
    for b, block in enumerate(blocks):
        groups.append(Group(f"seg.{b}.0", block[0].out_channels,
                            [_out(f"seg_decoder.blocks.{b}.0"), _in(f"seg_decoder.blocks.{b}.2")]))
        nxt = _in(f"seg_decoder.blocks.{b + 1}.0") if b + 1 < len(blocks) else _in("seg_decoder.classify")
        groups.append(Group(f"seg.{b}.1", block[2].out_channels, [_out(f"seg_decoder.blocks.{b}.2"), nxt]))
    return _dedupe(groups)


def _tensors(model: PLOP, member: Member) -> list[tuple[str, int]]:
    """(state-dict key, dimension) pairs a member slices."""
    module = model.get_submodule(member.path)
    parts = [(member.path, module)]
    if isinstance(module, ConvBN):
        parts = [(f"{member.path}.0", module[0])] + ([(f"{member.path}.1", module[1])] if member.side == "out" else [])
    out = []
    for path, m in parts:
        if member.side == "out":
            names = ["weight", "bias"] if not isinstance(m, nn.BatchNorm2d) else \
                ["weight", "bias", "running_mean", "running_var"]
            out += [(f"{path}.{n}", 0) for n in names if getattr(m, n, None) is not None]
        else:
            if isinstance(m, nn.Conv2d) and m.groups != 1:
                raise PruneChannelsError(f"{path}: a grouped convolution is a producer, not a reader, of its group")
            out.append((f"{path}.weight", 1))
    return out


def importance(model: PLOP, group: Group) -> torch.Tensor:
    """(size,) score of each channel of ``group``: folded filter L1 norms, layer-normalised, summed."""
    score = torch.zeros(group.size, dtype=torch.float64)
    for member in group.members:
        if member.side != "out":
            continue
        module = model.get_submodule(member.path)
        if isinstance(module, ConvBN):
            conv, bn = module[0], module[1]
            l1 = conv.weight.detach().abs().flatten(1).sum(1).double()
            l1 = l1 * (bn.weight.detach().abs().double() / torch.sqrt(bn.running_var.double() + bn.eps))
        elif isinstance(module, nn.Conv2d):
            l1 = module.weight.detach().abs().flatten(1).sum(1).double()
        else:
            raise PruneChannelsError(f"{member.path}: no importance rule for {type(module).__name__}")
        score += l1 / l1.mean().clamp_min(1e-12)
    return score


def shrink_width(width: int, ratio: float, multiple: int = 8) -> int:
    """``width`` channels less about ``ratio`` of them, rounded to ``multiple`` where the width allows it
    (at least ``multiple``); a width under 2 x ``multiple`` is rounded to whole channels (at least 1)."""
    kept = width * (1.0 - ratio)
    if width >= 2 * multiple:
        return max(multiple, multiple * round(kept / multiple))
    return max(1, round(kept))


def narrower_config(config: PLOPConfig, ratio: float, multiple: int = 8) -> PLOPConfig:
    """``config`` with the image-encoder widths, the image-code channels and the decoder widths cut by
    ``ratio`` (0.5 removes about half), rounded to ``multiple`` channels where a width allows it."""
    if not 0.0 <= ratio < 1.0:
        raise PruneChannelsError(f"the pruning ratio must be in [0, 1), got {ratio}; 0.5 removes half the channels")
    return config.replace(
        name=f"{config.name}-p{round(100 * ratio)}",
        image_widths=tuple(shrink_width(w, ratio, multiple) for w in config.image_widths),
        image_code_channels=shrink_width(config.image_code_channels, ratio, multiple),
        seg_widths=tuple(shrink_width(w, ratio, multiple) for w in config.seg_widths))


def slice_weights(model: PLOP, keep: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``model``'s state dict with each group's channels cut to ``keep[group name]`` (sorted indices)."""
    groups = {g.name: g for g in channel_groups(model)}
    plan: dict[tuple[str, int], list[tuple[int, int, int, torch.Tensor]]] = {}
    for name, idx in keep.items():
        g = groups[name]
        for member in g.members:
            for key, dim in _tensors(model, member):
                plan.setdefault((key, dim), []).append((member.offset, member.block, g.size, idx))
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for (key, dim), parts in plan.items():
        tensor = state[key]
        parts.sort(key=lambda p: p[0])
        assert sum(size * block for _, block, size, _ in parts) == tensor.shape[dim], (key, dim, parts)
        positions = torch.cat([offset + (idx[:, None] * block + torch.arange(block)).flatten()
                               for offset, block, _, idx in parts])
        state[key] = tensor.index_select(dim, positions).contiguous()
    return state


def count_macs(model: nn.Module, inputs: dict[str, torch.Tensor]) -> int:
    """Multiply-adds of one forward (torch.utils.flop_counter; LSTM cells are not counted)."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(**inputs)
    return int(counter.get_total_flops()) // 2


@dataclass(frozen=True)
class ChannelPruneReport:
    ratio: float
    params_before: int
    params_after: int
    macs_before: int
    macs_after: int
    config_before: str
    config_after: str
    criterion: str = "L1 of filters folded with batch norm, layer-normalised, summed over each channel group"

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__} | {
            "macs_note": "batch 1, N = max_neighbours, full graph (torch.utils.flop_counter; LSTM cells not counted)"}


def prune_channels(model: PLOP, ratio: float, multiple: int = 8) -> tuple[PLOP, ChannelPruneReport]:
    """A new PLOP of :func:`narrower_config` holding ``model``'s strongest channels (eval mode) and the
    before/after parameters and multiply-adds. ``model`` is not modified. Ratio 0 gives an equal copy."""
    if not isinstance(model, PLOP):
        raise PruneChannelsError(f"prune_channels expects a plop_deploy.model.PLOP, got {type(model).__name__}")
    model = model.eval()
    new_cfg = narrower_config(model.config, ratio, multiple)
    student = PLOP(new_cfg).eval()
    new_sizes = {g.name: g.size for g in channel_groups(student)}
    keep = {}
    for g in channel_groups(model):
        if new_sizes[g.name] > g.size:
            raise PruneChannelsError(f"group {g.name}: {new_sizes[g.name]} channels asked, {g.size} exist")
        score = importance(model, g)
        keep[g.name] = torch.sort(torch.topk(score, new_sizes[g.name], sorted=False).indices).values
    student.load_state_dict(slice_weights(model, keep), strict=True)  # shapes prove the graph valid
    feeds = model.example_inputs(batch=1)
    report = ChannelPruneReport(ratio=ratio, params_before=model.num_parameters(),
                                params_after=student.num_parameters(), macs_before=count_macs(model, feeds),
                                macs_after=count_macs(student, feeds), config_before=model.config.name,
                                config_after=new_cfg.name)
    return student, report
