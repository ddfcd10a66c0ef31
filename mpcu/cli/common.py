"""What every ``mpcu`` command shares: the one-line errors, the help formatter, the progress bar, argument types
and the options several commands take (one definition each: ``explore`` and ``sweep`` take the same ``--rounds``)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

from tqdm import tqdm

from mpcu.learn.model_config import (
    ACTION_TO,
    ATTENTIONS,
    CURIOSITY_INPUTS,
    CURIOSITY_TARGETS,
    INPUT_SCALES,
    JOINT_PLACES,
    MASSES,
    MODEL_KINDS,
    POSITIONS,
    VELOCITIES,
)
from mpcu.plan.names import PLANNER_NAMES
from mpcu.progress import Progress

EXIT_USAGE = 2


class CliError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help, with each option's default appended (as ``ArgumentDefaultsHelpFormatter``) where there is
    one to show: not for ``None`` (the help says what happens), flags, or a help that names its default already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not action.option_strings or any(action.default is v for v in (None, False, argparse.SUPPRESS))
                or "default" in text):
            return text
        return f"{text} (default %(default)s)"


class Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"mpcu: error: {message} (see `{self.prog} --help`)\n")
        sys.exit(EXIT_USAGE)


@contextmanager
def progress_bar(desc: str, *, unit: str = "it") -> Iterator[Any]:
    """A tqdm bar on stderr, fed by the core's ``on_progress`` callback."""
    bars: list[tqdm[Any]] = []  # created on the first report, so an early error prints one line only
    phase: list[str] = []  # the phase the bar counts

    def on_progress(p: Progress) -> None:
        if not bars:
            bars.append(tqdm(desc=desc, unit=unit, dynamic_ncols=True, leave=False, total=p.total))
        bar = bars[0]
        if phase and phase[0] != p.phase:  # each phase counts its own units from 0
            bar.reset(total=p.total)
        phase[:] = [p.phase]
        bar.total = p.total
        if p.unit:
            bar.unit = p.unit
        bar.set_description(f"{desc} {p.phase}".strip())
        if p.note:
            bar.set_postfix_str(p.note, refresh=False)
        elif p.metrics:
            bar.set_postfix({k: f"{v:.4g}" for k, v in p.metrics.items() if "heldout" in k or k == "lr"},
                            refresh=False)
        bar.update(p.step - bar.n)
        if p.note:
            bar.refresh()  # a note comes with no step: update(0) would not redraw

    try:
        yield on_progress
    finally:
        for bar in bars:
            bar.close()


def at_least(low: int, what: str) -> Callable[[str], int]:
    """An argument type: an integer ``>= low``, refused as ``expected WHAT, got ...``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


positive = at_least(1, "a positive integer")
non_negative = at_least(0, "a non-negative integer")


def resources(text: str) -> dict[str, float]:
    """An argument type: a JSON object of Ray custom resources each task asks for, e.g. ``{"worker": 1}``."""
    try:
        value = json.loads(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a JSON object such as '{{\"worker\": 1}}', got {text!r}") from None
    if not isinstance(value, dict) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v < float("inf") for v in value.values()):
        raise argparse.ArgumentTypeError(f"expected a JSON object of non-negative numbers, got {text!r}")
    clash = sorted({"CPU", "GPU"} & set(value))
    if clash:
        raise argparse.ArgumentTypeError(f"{clash[0]} is not a custom resource (CPUs: --ray-cpus)")
    return {str(k): float(v) for k, v in value.items()}


def name_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """An argument type: comma-separated names, each one of ``choices``."""

    def parse(text: str) -> list[str]:
        names = [s.strip() for s in text.split(",") if s.strip()]
        unknown = [n for n in names if n not in choices]
        if not names or unknown:
            raise argparse.ArgumentTypeError(f"unknown name {(unknown or [text])[0]!r} (choose from "
                                             f"{', '.join(choices)})")
        return names

    return parse


@dataclasses.dataclass(frozen=True)
class Option:
    """A command-line option several commands share: its flag, type, choices and help (which names the default)."""

    flag: str
    help: str
    type: Callable[[str], Any] | None = None
    choices: Sequence[str] | None = None

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")


def model_options(parser: argparse.ArgumentParser, scenes: Sequence[str], *, planner: bool,
                  ensemble: bool = False) -> None:
    """What every command that uses a trained model takes: its scene, (``planner``) how actions are searched, and
    the run directory (the scene's shipped model by default; with ``ensemble``, ``--run`` repeated: a list)."""
    parser.add_argument("--env", required=True, choices=scenes, help="the scene")
    if planner:
        parser.add_argument("--planner", required=True, choices=sorted(PLANNER_NAMES), help="how actions are searched")
    if ensemble:
        parser.add_argument("--run", action="append", help="run directory (default: the shipped model); repeated, "
                            "the runs as one model, each step the mean of their predicted next states")
    else:
        parser.add_argument("--run", help="run directory (default: the shipped model)")


def add_options(parser: argparse.ArgumentParser, options: Sequence[Option]) -> None:
    """Add ``options`` (each unset by default: the command's config keeps its own default)."""
    for o in options:
        kwargs: dict[str, Any] = {"help": o.help}
        if o.choices is not None:
            kwargs["choices"] = o.choices
        elif o.type is not None:
            kwargs["type"] = o.type
        parser.add_argument(o.flag, **kwargs)


def given(args: argparse.Namespace, options: Sequence[Option]) -> dict[str, Any]:
    """The ``options`` set on the command line, as config overrides (``dest: value``)."""
    return {o.dest: getattr(args, o.dest) for o in options if getattr(args, o.dest, None) is not None}


def scene_steps() -> str:
    """The explore dynamics steps a round, for a help text: the default and each scene that differs."""
    from mpcu.explore.config import DEFAULT_STEPS, SCENE_STEPS

    return ", ".join([str(DEFAULT_STEPS), *(f"{env} {n}" for env, n in SCENE_STEPS.items())])


def model_sizes(field: str) -> str:
    """Each model kind's explore default of ``field`` (``hidden``, ``layers``), for a help text."""
    from mpcu.explore.config import MODEL_SIZES

    return ", ".join(f"{kind} {sizes[field]}" for kind, sizes in MODEL_SIZES.items())


def explore_options() -> list[Option]:
    """What ``mpcu explore`` (and an explore sweep) may change of :class:`~mpcu.explore.config.ExploreConfig`."""
    from mpcu.explore.config import ExploreConfig

    e = ExploreConfig()
    return [
        Option("--rounds", f"rounds after the initial random data (default {e.rounds})", positive),
        Option("--per-round", f"scenarios added per round (default {e.per_round})", positive),
        Option("--initial", f"random scenarios of round 0 (default {e.initial})", positive),
        Option("--steps", f"dynamics optimiser steps per round (default: the scene's, {scene_steps()})", positive),
        Option("--curiosity-steps", f"curiosity optimiser steps per round (default {e.curiosity_steps})", positive),
        Option("--curiosity-target", "what the curiosity predicts: the dynamics model's one-step error, or its error "
               f"along its own rollout (default {e.curiosity_target})", choices=CURIOSITY_TARGETS),
        Option("--curiosity-inputs", "what the curiosity sees besides the action: the state, or on an arm that and "
               f"the links' offsets from the objects (default {e.curiosity_inputs})", choices=CURIOSITY_INPUTS),
        Option("--budget", "model transitions per decision (default 256 candidates' worth)", positive),
        Option("--model", f"dynamics model kind (default {e.model})", choices=MODEL_KINDS),
        Option("--hidden", f"dynamics hidden width, the transformer's token width (default: the model kind's, "
               f"{model_sizes('hidden')})", positive),
        Option("--batch-size", f"transitions or scenarios per optimiser step (default {e.batch_size})", positive),
        Option("--layers", "the MLP's hidden layers, the transformer's attention blocks (default: the model kind's, "
               f"{model_sizes('layers')})", positive),
        Option("--joint-places", "where the transformer places an arm's joint tokens in their relations: at their "
               f"angles, or at the middle of their links (default {e.joint_places})", choices=JOINT_PLACES),
        Option("--test-n", f"cases per fixed test set (default {e.test_n})", positive),
    ]


def train_options(*, axis: bool = True) -> list[Option]:
    """What ``mpcu train`` (and a train sweep, whose axis is the model kind: ``axis=False``) may change of
    :class:`~mpcu.learn.train.TrainConfig`."""
    from mpcu.learn.train import TrainConfig

    t = TrainConfig()
    return [
        Option("--steps", f"dynamics optimiser steps (default {t.steps})", positive),
        Option("--curiosity-steps", f"curiosity optimiser steps (default {t.curiosity_steps})", positive),
        Option("--curiosity-target", "what the curiosity predicts: the dynamics model's one-step error, or its error "
               f"along its own rollout (default {t.curiosity_target})", choices=CURIOSITY_TARGETS),
        Option("--curiosity-inputs", "what the curiosity sees besides the action: the state, or on an arm that and "
               f"the links' offsets from the objects (default {t.curiosity_inputs})", choices=CURIOSITY_INPUTS),
        Option("--batch-size", f"scenarios per optimiser step (default {t.batch_size})", positive),
        Option("--hidden", f"dynamics hidden width (the transformer's token width: try 64; default {t.hidden})",
               positive),
        Option("--layers", f"the MLP's hidden layers, the transformer's attention blocks (default {t.layers})",
               positive),
        Option("--action-to", "which of the transformer's tokens see the action: all, or actuated (the rows it acts "
               f"on: the ball, the joints; default {t.action_to})", choices=ACTION_TO),
        Option("--passes", "times the transformer applies its attention blocks, the same weights each time "
               f"(default {t.passes})", positive),
        *([Option("--seed", f"seed of the split, initialisation and batches (default {t.seed})", int),
           Option("--model", f"dynamics model: mlp (a fixed N) or transformer (any N; default {t.model})",
                  choices=MODEL_KINDS)] if axis else []),
        Option("--rollout-steps", f"train on k-step open-loop rollouts (default {t.rollout_steps}: one step)",
               positive),
        Option("--attention", "the transformer's attention over the other objects: softmax, or sigmoid gates whose "
               f"messages add (default {t.attention})", choices=ATTENTIONS),
        Option("--joint-places", "where the transformer places an arm's joint tokens in their relations: at their "
               f"angles, or at the middle of their links (default {t.joint_places})", choices=JOINT_PLACES),
        Option("--neighbour-radius", "the transformer's interaction radius in body sizes, looking one control step "
               f"ahead (try 1.9; default {t.neighbour_radius:g}: every pair)", float),
        Option("--height-cap", "the transformer's height cap in body sizes: its tokens see anything higher as this "
               f"high (default {t.height_cap:g}; 0: none)", float),
        Option("--height-lookahead", "control steps the capped height looks ahead along a falling body's velocity "
               f"(default {t.height_lookahead:g}: the height now)", float),
        Option("--positions", "the transformer's position change: learned, or integrated from its velocities plus "
               f"a learned residual (default {t.positions})", choices=POSITIONS),
        Option("--velocities", "the transformer's velocity change: decoded, or forces (its own, the floor's and "
               "antisymmetric pair forces over a mass per category; needs --positions integrated; default "
               f"{t.velocities})", choices=VELOCITIES),
        Option("--masses", "the pair forces' masses: category (one each, learned), or wx (times exp of each row's "
               f"wx, where scripts/tower_mass_pilot.py writes its log mass factor; default {t.masses})",
               choices=MASSES),
        Option("--inputs", "how the transformer scales its normalised inputs: linear, or asinh (logarithmic beyond "
               f"about one spread; default {t.inputs})", choices=INPUT_SCALES),
        Option("--ema", "keep the moving average of the dynamics weights, this decay per step (try 0.999; default "
               f"{t.ema:g}: the last step's)", float),
        Option("--weight-decay", "decoupled weight decay of the dynamics optimiser (AdamW; default "
               f"{t.weight_decay:g}: plain Adam)", float),
        Option("--input-noise", f"noise injection: input noise in per-step changes (default {t.input_noise:g}: none)",
               float),
    ]
