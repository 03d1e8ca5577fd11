"""Prompt text, prompt building and the answer parser of the semantic filter."""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import re
from typing import Sequence, Union

import numpy as np

from fidel_ros.core.choices import VERDICTS
from fidel_ros.errors import SemanticError

SYSTEM_PROMPT = (
    'You monitor a robot that executes a manipulation task learned from expert '
    'demonstrations. An anomaly detector has flagged the current camera frame as different '
    'from the demonstrations. First compare the reference image with the current one and '
    'read the heatmap: say in a few words what differs (which object, where in the image, '
    'how: moved, missing, added, dropped, lit differently). Then decide whether the robot '
    'is failing at its task (it must be stopped) or whether the difference is harmless '
    '(benign: lighting, a person in the background, a slightly different but still correct '
    'motion, ...). Answer with one JSON object and nothing else, keys in this order: '
    '{"difference": "<what differs: object, where, how>", '
    '"verdict": "failure" | "benign", "explanation": "<one short sentence>"}.'
)

# The answer's JSON schema, sent as response_format where the server enforces it.
JUDGE_SCHEMA: dict = {
    'type': 'object',
    'properties': {
        'difference': {'type': 'string'},
        'verdict': {'type': 'string', 'enum': list(VERDICTS)},
        'explanation': {'type': 'string'},
    },
    'required': ['difference', 'verdict', 'explanation'],
    'additionalProperties': False,
}
BASELINE_SCHEMA: dict = {
    'type': 'object',
    'properties': {
        'verdict': {'type': 'string', 'enum': list(VERDICTS)},
        'explanation': {'type': 'string'},
    },
    'required': ['verdict', 'explanation'],
    'additionalProperties': False,
}

BASELINE_SYSTEM_PROMPT = (
    'You monitor a robot that executes a manipulation task learned from expert '
    'demonstrations. Decide from the most recent camera frames whether the robot is failing '
    'at its task (it must be stopped) or executing it correctly so far (benign). '
    'Answer with one JSON object and nothing else: '
    '{"verdict": "failure" | "benign", "explanation": "<one short sentence>"}.'
)

# A prompt is text interleaved with RGB images, so that each image sits next to its label.
Part = Union[str, np.ndarray]


class InvalidRequestError(SemanticError, ValueError):
    """A judge request carries something that is not a task text or an RGB image."""


class UnparseableAnswerError(SemanticError, ValueError):
    """A VLM answer that states no clear verdict."""


@dataclass
class Prompt:
    """A system text plus user parts (strings and uint8 RGB images, in order).

    ``schema`` is the JSON schema of the expected answer (for structured output);
    ``clip`` is the number of extra frames before the current one that the parts hold, and
    ``without_clip`` the same prompt without them (for servers that take fewer images).
    """

    system: str
    parts: list[Part] = field(default_factory=list)
    schema: dict | None = None
    clip: int = 0
    without_clip: 'Prompt | None' = None

    @property
    def images(self) -> list[np.ndarray]:
        return [p for p in self.parts if isinstance(p, np.ndarray)]

    @property
    def text(self) -> str:
        """The user text alone (images left out), e.g. for logs."""
        return ''.join(p for p in self.parts if isinstance(p, str))


@dataclass
class CameraImages:
    """One camera's images of an anomalous frame set: its current frame, its reference frame
    at the aligned step and its heatmap overlay."""

    camera: str
    current_rgb: np.ndarray
    reference_rgb: np.ndarray | None = None
    heatmap_rgb: np.ndarray | None = None


@dataclass
class JudgeRequest:
    """What the semantic filter is asked about one anomalous frame (set).

    ``reference_rgb``, ``current_rgb`` and ``heatmap_rgb`` are the (first) camera's;
    ``camera`` names it and ``other_cameras`` holds the images of every other camera of the
    frame set, so one request shows every camera, each image labelled with its camera
    (docs/method.md, step 14). ``recent_rgb``: the first camera's frames just before the
    current one, oldest first; the filter sends the last of them as a short clip where the
    server accepts several images. ``evidence``: what the detector measured, in words (each
    channel as a share of its band: which camera saw it, whether the joints did).
    """

    task: str
    reference_rgb: np.ndarray | None
    current_rgb: np.ndarray
    heatmap_rgb: np.ndarray | None = None
    frame_index: int | None = None
    stamp_ns: int | None = None
    score: float | None = None
    recent_rgb: Sequence[np.ndarray] = ()
    camera: str = ''
    other_cameras: Sequence[CameraImages] = ()
    evidence: str = ''


@dataclass
class Answer:
    """A parsed VLM answer."""

    verdict: str
    explanation: str
    difference: str = ''


def check_rgb(image: object, what: str) -> np.ndarray:
    """Return `image` if it is a uint8 (H, W, 3) array, else raise InvalidRequestError."""
    if not isinstance(image, np.ndarray):
        raise InvalidRequestError(
            f'{what} must be a numpy uint8 RGB array of shape (H, W, 3), '
            f'got {type(image).__name__}')
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 \
            or image.shape[0] < 1 or image.shape[1] < 1:
        raise InvalidRequestError(
            f'{what} must be a uint8 RGB array of shape (H, W, 3), '
            f'got dtype {image.dtype} and shape {image.shape}')
    return image


def _check_task(task: object) -> str:
    if not isinstance(task, str) or not task.strip():
        raise InvalidRequestError(
            'the task description is empty: pass --task "..." (node parameter '
            'task_description) or store one in the memory')
    return task.strip()


def build_judge_prompt(req: JudgeRequest, system: str = SYSTEM_PROMPT,
                       clip_frames: int = 1) -> Prompt:
    """The prompt for one anomalous frame: task, reference, current frame, heatmap overlay;
    for a frame set of several cameras, those three of each camera in turn, each labelled
    with its camera.

    ``clip_frames`` > 1 puts up to that many frames (the last of ``req.recent_rgb`` and the
    current one) as a short clip before the (first camera's) heatmap. ``req.evidence``, what
    the detector measured (fidel_ros.runtime.channels.detector_evidence), follows the images.
    """
    task = _check_task(req.task)
    current = check_rgb(req.current_rgb, 'current_rgb')
    recent = list(req.recent_rgb)[-(clip_frames - 1):] if clip_frames > 1 else []
    several = bool(req.other_cameras)
    parts: list[Part] = [f'Task of the robot: {task}\n']
    if several:
        names = [req.camera or 'camera 1'] + [c.camera for c in req.other_cameras]
        parts.append(f'The robot has {len(names)} cameras ({", ".join(names)}); each image '
                     'below names its camera.\n')
    n = 1
    n = _camera_parts(parts, n, req.camera if several else '', req.reference_rgb, current,
                      req.heatmap_rgb, recent, '')
    for i, other in enumerate(req.other_cameras):
        n = _camera_parts(parts, n, other.camera, other.reference_rgb,
                          check_rgb(other.current_rgb, f'other_cameras[{i}].current_rgb'),
                          other.heatmap_rgb, [], f'other_cameras[{i}].')
    if req.evidence:
        parts.append(f'{req.evidence}\n')
    what = 'reference and the current frame' + (' of each camera' if several else '')
    parts.append(f'First describe what differs between the {what} (object, where, how), then '
                 'say whether the robot is failing at the task or the difference is benign. '
                 'Answer with the JSON object only.')
    fallback = build_judge_prompt(req, system, clip_frames=1) if recent else None
    return Prompt(system=system, parts=parts, schema=JUDGE_SCHEMA, clip=len(recent),
                  without_clip=fallback)


def _camera_parts(parts: list[Part], n: int, camera: str, reference: np.ndarray | None,
                  current: np.ndarray, heatmap: np.ndarray | None,
                  recent: Sequence[np.ndarray], field_prefix: str) -> int:
    """One camera's labelled images appended to ``parts`` (``camera`` '': the one camera,
    unnamed); returns the next image number. ``field_prefix`` names the request field of
    the camera's images in a refusal."""
    of = f' of camera {camera}' if camera else ''
    label = f'camera {camera}' if camera else 'the robot camera'
    if reference is not None:
        parts += [f'Image {n}, reference{of}: what an expert demonstration looked like at the '
                  'same stage of the task.\n',
                  check_rgb(reference, f'{field_prefix}reference_rgb'), '\n']
        n += 1
    for i, frame in enumerate(recent):
        parts += [f'Image {n}, {label} {len(recent) - i} frame(s) before the current one.\n',
                  check_rgb(frame, f'recent_rgb[{i}]'), '\n']
        n += 1
    parts += [f'Image {n}, current: {label} now.\n', current, '\n']
    n += 1
    if heatmap is not None:
        parts += [f'Image {n}, heatmap overlay{of}: the current frame with the regions where '
                  'the detector found the largest difference from the demonstrations '
                  'highlighted (warm colours).\n',
                  check_rgb(heatmap, f'{field_prefix}heatmap_rgb'), '\n']
        n += 1
    return n


def build_baseline_prompt(task: str, frames: Sequence[np.ndarray],
                          system: str = BASELINE_SYSTEM_PROMPT) -> Prompt:
    """The VLM-only baseline's prompt: the task and the most recent frames, oldest first."""
    task = _check_task(task)
    if not frames:
        raise InvalidRequestError('the VLM-only baseline needs at least one frame')
    parts: list[Part] = [f'Task of the robot: {task}\n'
                         f'The last {len(frames)} camera frames, oldest first:\n']
    for i, frame in enumerate(frames):
        parts += [f'Frame {i + 1}:\n', check_rgb(frame, f'frame {i + 1}'), '\n']
    parts.append('Is the robot failing at the task? Answer with the JSON object only.')
    return Prompt(system=system, parts=parts, schema=BASELINE_SCHEMA)


_FENCE = re.compile(r'```[ \t]*(?:json|JSON)?[ \t]*\n?(.*?)```', re.DOTALL)
_KEYWORD = re.compile(
    r'^[\s*_#>`"\']*(?:(?:final\s+)?(?:verdict|answer)[*_`"\']*\s*[:=\-][\s*_`"\']*)?'
    r'(failure|benign)\b[*_`"\']*\s*(?:[:\-\u2013\u2014.,;!)]|$|\s)\s*(.*)$',
    re.IGNORECASE | re.DOTALL)
_DIFFERENCE = re.compile(r'^[\s*_#>`"\']*(?:the\s+)?difference[*_`"\']*\s*[:=\-][\s*_`"\']*',
                         re.IGNORECASE)
_VERDICT_LABEL = re.compile(r'[\s*_#>`"\']*\b(?:final\s+)?(?:verdict|answer)\b[*_`"\']*\s*[:=\-]',
                            re.IGNORECASE)
_WORD = {v: re.compile(rf'\b{v}\b', re.IGNORECASE) for v in VERDICTS}


def _from_json(text: str) -> Answer:
    try:
        # strict=False: raw control characters inside strings (small models emit them)
        obj = json.loads(text, strict=False)
    except json.JSONDecodeError as exc:
        raise UnparseableAnswerError(f'invalid JSON ({exc.msg})') from None
    if not isinstance(obj, dict) or 'verdict' not in obj:
        raise UnparseableAnswerError('JSON answer has no "verdict" field')
    verdict = obj['verdict']
    if not isinstance(verdict, str) or verdict.strip().lower() not in VERDICTS:
        raise UnparseableAnswerError(
            f'JSON verdict must be "failure" or "benign", got {verdict!r}')
    explanation = obj.get('explanation', '')
    if not isinstance(explanation, str):
        raise UnparseableAnswerError('JSON "explanation" is not a string')
    difference = obj.get('difference', '')
    if not isinstance(difference, str):
        raise UnparseableAnswerError('JSON "difference" is not a string')
    return Answer(verdict.strip().lower(), explanation.strip(), difference.strip())


def parse_verdict(text: str | None) -> tuple[str, str]:
    """Parse a VLM answer into (verdict, explanation); see parse_answer."""
    answer = parse_answer(text)
    return answer.verdict, answer.explanation


def parse_answer(text: str | None) -> Answer:
    """Parse a VLM answer into its verdict, explanation and description of the difference.

    Accepted: a JSON object {"difference": "...", "verdict": "failure"|"benign",
    "explanation": "..."} (difference optional), a fenced ```json block holding one, or a
    clear leading keyword ("failure: ...", "Benign - ...", "Verdict: failure. ..."),
    optionally after a "Difference: ..." part that ends at a line break or at "Verdict:".
    Anything else, an empty answer, an answer whose verdict part names both verdicts, or
    fenced blocks that disagree raises UnparseableAnswerError.
    """
    if text is None or not text.strip():
        raise UnparseableAnswerError('empty answer')
    text = text.strip()
    if text.startswith('{'):
        return _from_json(text)
    blocks = _FENCE.findall(text)
    if blocks:
        answers = [_from_json(b.strip()) for b in blocks]
        if len({a.verdict for a in answers}) > 1:
            raise UnparseableAnswerError('contradictory answer: fenced blocks disagree')
        return answers[0]
    difference = ''
    lead = _DIFFERENCE.match(text)
    if lead is not None:
        rest = text[lead.end():]
        label = _VERDICT_LABEL.search(rest)
        cut = label.start() if label is not None else rest.find('\n')
        if cut < 0:
            raise UnparseableAnswerError('a "Difference:" part but no verdict after it')
        difference, text = rest[:cut].strip(), rest[cut:].strip()
    match = _KEYWORD.match(text)
    if match is None:
        raise UnparseableAnswerError('no JSON object and no leading "failure"/"benign" keyword')
    verdict = match.group(1).lower()
    other = VERDICTS[1 - VERDICTS.index(verdict)]
    if _WORD[other].search(text):
        raise UnparseableAnswerError(
            f'contradictory answer: it says both "{verdict}" and "{other}"')
    return Answer(verdict, match.group(2).strip(), difference)
