"""Semantic filter backends (none, fixed, openai, transformers) and the SemanticFilter."""

from __future__ import annotations

import base64
from dataclasses import dataclass
import ipaddress
import json
import logging
import os
import threading
import time
from typing import Any, Mapping, Protocol
import urllib.parse

import httpx
from PIL import Image

from ..errors import SemanticError
from ..core.device import DeviceError, resolve_device
from ..io.images import rgb_to_jpeg
from .prompt import (JudgeRequest, Prompt, UnparseableAnswerError, VERDICTS,
                     build_judge_prompt, parse_answer)

# torch and transformers (seconds to import) are imported by the transformers backend where
# it needs them: the CLI's parser and the openai backend run without them.

_log = logging.getLogger(__name__)

DEFAULT_MODEL = 'Qwen/Qwen2.5-VL-7B-Instruct'
DEFAULT_URL = 'http://localhost:8000/v1'
BACKENDS = ('none', 'openai', 'transformers', 'fixed')
ON_ERROR = ('failure', 'benign')
# auto: send the answer's JSON schema, and without it from then on if the server refuses it
RESPONSE_FORMATS = ('auto', 'json_schema', 'json_object', 'none')
# What 'auto' tries, in order: OpenAI's json_schema (vLLM, Ollama, llama.cpp's server,
# OpenAI), {"type": "json_object", "schema": ...} (llama-cpp-python's server), nothing.
STRUCTURED_LADDER = ('json_schema', 'json_object+schema', 'none')


class VlmConfigError(SemanticError, ValueError):
    """A semantic filter setting is wrong (unknown backend, bad URL, bad policy, ...)."""


class VlmSetupError(SemanticError, FileNotFoundError):
    """A VLM's weights or files cannot be found."""


class BackendError(SemanticError, RuntimeError):
    """A backend call failed; the message says why (it ends up in Verdict.error)."""


class BackendTimeout(BackendError):
    """A backend call ran past its timeout."""


class BackendHTTPError(BackendError):
    """The server answered with an HTTP error status."""

    def __init__(self, status: int, detail: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.detail = detail


@dataclass
class Verdict:
    """The semantic filter's answer about one anomalous frame.

    ok is False when the failure policy was applied (error, timeout or unparseable answer);
    error then says why. difference is the model's description of what differs from the
    reference (object, where, how), asked for before the verdict.
    """

    verdict: str
    explanation: str
    backend: str
    ok: bool = True
    error: str | None = None
    raw_text: str = ''
    latency_s: float = 0.0
    difference: str = ''


class Backend(Protocol):
    """What a backend does: turn a prompt into the model's raw answer text."""

    name: str

    def complete(self, prompt: Prompt, timeout: float) -> str:
        """Answer `prompt` within `timeout` seconds or raise BackendError."""
        ...

    def close(self) -> None:
        ...


class NoneBackend:
    """No VLM: every anomaly is a failure (the conservative default)."""

    name = 'none'

    def complete(self, prompt: Prompt, timeout: float) -> str:
        return json.dumps({'difference': '', 'verdict': 'failure',
                           'explanation': 'no VLM configured: every anomaly is a failure'})

    def close(self) -> None:
        pass


class FixedBackend:
    """A real backend that answers a fixed verdict after `delay_s` (tests, dry runs).

    It honours the timeout like a remote model: a delay longer than the timeout raises
    BackendTimeout once the timeout has passed. close() cuts a pending delay short.
    """

    name = 'fixed'

    def __init__(self, verdict: str = 'failure', delay_s: float = 0.0,
                 text: str | None = None) -> None:
        if text is None and verdict not in VERDICTS:
            raise VlmConfigError(f'fixed verdict must be one of {VERDICTS}, got {verdict!r}')
        if delay_s < 0:
            raise VlmConfigError(f'fixed delay must be >= 0 s, got {delay_s}')
        self.verdict = verdict
        self.delay_s = float(delay_s)
        self.text = text
        self._closed = threading.Event()

    def complete(self, prompt: Prompt, timeout: float) -> str:
        if self._closed.wait(min(self.delay_s, timeout)):
            raise BackendError('backend closed during the call')
        if self.delay_s > timeout:
            raise BackendTimeout(f'timeout: no answer within {timeout:g} s')
        if self.text is not None:
            return self.text
        return json.dumps({'verdict': self.verdict,
                           'explanation': f'fixed answer after {self.delay_s:g} s'})

    def close(self) -> None:
        self._closed.set()


def chat_completions_url(url: str) -> str:
    """The chat-completions endpoint for a base URL.

    'http://host:8000' -> 'http://host:8000/v1/chat/completions'; a URL with a path
    ('http://host:11434/v1', 'https://x/openai/v1') gets '/chat/completions' appended; a URL
    that already ends in '/chat/completions' is used as it is.
    """
    parsed = urllib.parse.urlsplit(url.strip())
    if parsed.scheme not in ('http', 'https') or not parsed.netloc:
        raise VlmConfigError(f'VLM URL {redact_url(url.strip())!r} is not an http(s) URL: '
                             f'use e.g. --vlm-url {DEFAULT_URL}')
    path = parsed.path.rstrip('/')
    if not path:
        path = '/v1/chat/completions'
    elif not path.endswith('/chat/completions'):
        path += '/chat/completions'
    return urllib.parse.urlunsplit((parsed.scheme, parsed.netloc, path, parsed.query, ''))


def redact_url(url: str) -> str:
    """`url` without the user name and password it may embed (for errors and logs)."""
    parsed = urllib.parse.urlsplit(url)
    if '@' not in parsed.netloc:
        return url
    host = parsed.netloc.rsplit('@', 1)[1]
    return urllib.parse.urlunsplit((parsed.scheme, f'***@{host}', parsed.path, parsed.query,
                                    parsed.fragment))


def is_loopback_url(url: str) -> bool:
    """True when the URL's host is this machine (localhost, 127.0.0.0/8, ::1)."""
    host = (urllib.parse.urlsplit(url).hostname or '').lower()
    if host == 'localhost' or host.endswith('.localhost'):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _message_text(body: Any) -> str:
    try:
        content = body['choices'][0]['message']['content']
    except (KeyError, IndexError, TypeError):
        raise BackendError('malformed response: no choices[0].message.content') from None
    if content is None:
        return ''
    if isinstance(content, list):
        return ''.join(p.get('text', '') for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise BackendError('malformed response: message content is not text')
    return content


class OpenAIBackend:
    """Any OpenAI-compatible chat-completions endpoint (vLLM, Ollama, llama.cpp, hosted APIs).

    `timeout` bounds a whole judgement: retries (after connection errors, HTTP 429 and 5xx,
    with exponential backoff) happen only while time is left, and the answer is read in
    chunks against the same deadline, so a server that drips bytes cannot stretch it. A
    read timeout is not retried.

    Structured output (`response_format`): 'auto' sends the prompt's JSON schema
    (`{"type": "json_schema", ...}`, which vLLM, Ollama, llama.cpp's server and OpenAI
    enforce) and, when the server answers 400/422 about it, steps down STRUCTURED_LADDER
    and remembers the step (`structured_output`); 'json_schema' never falls back,
    'json_object' asks for any JSON object, 'none' sends nothing. A clip of frames (prompt.clip) is
    likewise dropped for good after a 400/422 that limits the number of images.

    Credentials stay with the configured host: redirects are never followed (a 3xx is an
    error naming where it pointed), a loopback URL never goes through a proxy (other hosts
    honour http(s)_proxy and no_proxy), and a user name or password in the URL never
    appears in an error.
    """

    MAX_RESPONSE_BYTES = 4 * 1024 * 1024

    name = 'openai'

    def __init__(self, url: str = DEFAULT_URL, model: str = DEFAULT_MODEL,
                 api_key_env: str | None = 'OPENAI_API_KEY', max_tokens: int = 128,
                 retries: int = 1, backoff_s: float = 0.5, jpeg_quality: int = 90,
                 max_image_side: int | None = 1024, json_mode: bool = False,
                 response_format: str = 'auto') -> None:
        if not model:
            raise VlmConfigError('the openai backend needs a model name: --vlm-model NAME')
        if retries < 0:
            raise VlmConfigError(f'retries must be >= 0, got {retries}')
        if response_format not in RESPONSE_FORMATS:
            raise VlmConfigError(f'response_format must be one of {RESPONSE_FORMATS}, got '
                                 f'{response_format!r}')
        self._url = chat_completions_url(url)
        self.endpoint = redact_url(self._url)  # what errors and logs show
        self._secrets = [urllib.parse.unquote(v) for v in
                         (urllib.parse.urlsplit(self._url).username,
                          urllib.parse.urlsplit(self._url).password) if v]
        self._direct = is_loopback_url(self._url)
        self.model = model
        self.api_key_env = api_key_env
        self.max_tokens = int(max_tokens)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.jpeg_quality = int(jpeg_quality)
        self.max_image_side = max_image_side
        self.response_format = 'json_object' if json_mode else response_format
        # auto: the rung of STRUCTURED_LADDER in use, confirmed once a server accepted it
        self.structured_output = STRUCTURED_LADDER[0]
        self.structured_confirmed = False
        # None until the server has accepted or refused several images (a clip)
        self.clip_supported: bool | None = None

    def _effective(self, prompt: Prompt) -> Prompt:
        """The prompt as sent: without its clip once the server has refused several images."""
        if prompt.clip and self.clip_supported is False and prompt.without_clip is not None:
            return prompt.without_clip
        return prompt

    def request_body(self, prompt: Prompt) -> dict[str, Any]:
        prompt = self._effective(prompt)
        content: list[dict[str, Any]] = []
        for part in prompt.parts:
            if isinstance(part, str):
                content.append({'type': 'text', 'text': part})
            else:
                data = base64.b64encode(
                    rgb_to_jpeg(part, self.jpeg_quality, self.max_image_side)).decode('ascii')
                content.append({'type': 'image_url',
                                'image_url': {'url': f'data:image/jpeg;base64,{data}'}})
        body: dict[str, Any] = {
            'model': self.model,
            'messages': [{'role': 'system', 'content': prompt.system},
                         {'role': 'user', 'content': content}],
            'temperature': 0,
            'max_tokens': self.max_tokens,
        }
        format_ = self._response_format(prompt)
        if format_ is not None:
            body['response_format'] = format_
        return body

    def _response_format(self, prompt: Prompt) -> dict[str, Any] | None:
        mode = self.response_format
        if mode == 'none':
            return None
        if mode == 'json_object' or prompt.schema is None:
            return {'type': 'json_object'} if mode != 'auto' else None
        rung = STRUCTURED_LADDER[0] if mode == 'json_schema' else self.structured_output
        if rung == 'json_schema':
            return {'type': 'json_schema',
                    'json_schema': {'name': 'fidel_verdict', 'strict': True,
                                    'schema': prompt.schema}}
        if rung == 'json_object+schema':
            return {'type': 'json_object', 'schema': prompt.schema}
        return None

    def _refused(self, exc: BackendHTTPError, body: dict[str, Any], sent: Prompt) -> bool:
        """True (and remembered) when a 400/422 refuses what a plainer request leaves out.

        llama-cpp-python's server answers a response_format it does not know with a 500
        whose message names it: that counts too (after the usual retry of a 5xx).
        """
        detail = exc.detail.lower()
        names_format = 'response_format' in detail or 'json_schema' in detail
        if exc.status not in (400, 422) and not (exc.status == 500 and names_format):
            return False
        if (self.response_format == 'auto' and 'response_format' in body
                and (names_format or 'schema' in detail or 'grammar' in detail)):
            rung = STRUCTURED_LADDER.index(self.structured_output)
            self.structured_output = STRUCTURED_LADDER[rung + 1]
            return True
        if (sent.clip and sent.without_clip is not None and 'image' in detail
                and any(w in detail for w in ('at most', 'limit', 'too many', 'maximum',
                                              'only', 'max'))):
            self.clip_supported = False
            return True
        return False

    def complete(self, prompt: Prompt, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            sent = self._effective(prompt)
            body = self.request_body(prompt)
            try:
                text = self._exchange(body, deadline, timeout)
            except BackendHTTPError as exc:
                if not self._refused(exc, body, sent):
                    raise
                continue
            if 'response_format' in body:
                self.structured_confirmed = True
            if sent.clip:
                self.clip_supported = True
            return text

    def _headers(self) -> dict[str, str]:
        headers = {'Content-Type': 'application/json', 'Accept': 'application/json'}
        key = os.environ.get(self.api_key_env) if self.api_key_env else None
        if key:
            headers['Authorization'] = f'Bearer {key}'
        return headers

    def _redact(self, text: str) -> str:
        """Text from the server or the HTTP stack without the URL's or the key's secrets."""
        key = os.environ.get(self.api_key_env) if self.api_key_env else None
        for secret in self._secrets + ([key] if key else []):
            text = text.replace(secret, '***')
        return text

    def _client(self, timeout: float) -> httpx.Client:
        # trust_env=False for loopback: no proxy may see a request meant for this machine.
        return httpx.Client(timeout=httpx.Timeout(timeout), follow_redirects=False,
                            trust_env=not self._direct)

    def _post(self, data: bytes, deadline: float) -> tuple[int, bytes]:
        """POST and read the whole answer before `deadline`; (status, body)."""
        with self._client(max(deadline - time.monotonic(), 0.001)) as client:
            with client.stream('POST', self._url, content=data,
                               headers=self._headers()) as resp:
                if resp.is_redirect:
                    where = redact_url(resp.headers.get('location', '?'))
                    raise BackendError(
                        f'HTTP {resp.status_code} from {self.endpoint} redirects to {where}: '
                        'redirects are not followed (credentials stay with the configured '
                        'host); set the VLM URL to the final address')
                chunks, size = [], 0
                for chunk in resp.iter_bytes():
                    if time.monotonic() >= deadline:
                        raise httpx.ReadTimeout('deadline passed while reading the answer')
                    size += len(chunk)
                    if size > self.MAX_RESPONSE_BYTES:
                        raise BackendError(f'malformed response: more than '
                                           f'{self.MAX_RESPONSE_BYTES} bytes from '
                                           f'{self.endpoint}')
                    chunks.append(chunk)
                return resp.status_code, b''.join(chunks)

    def _exchange(self, body: dict[str, Any], deadline: float, timeout: float) -> str:
        data = json.dumps(body).encode('utf-8')
        attempt = 0
        while True:
            if deadline - time.monotonic() <= 0:
                raise BackendTimeout(f'timeout: no answer within {timeout:g} s')
            try:
                status, raw = self._post(data, deadline)
                if 200 <= status < 300:
                    break
                detail = self._redact(raw[:300].decode('utf-8', 'replace').strip())
                error: BackendError = BackendHTTPError(
                    status, detail, f'HTTP {status} from {self.endpoint}: {detail or "no body"}')
                retry = status == 429 or status >= 500
            except httpx.TimeoutException:
                raise BackendTimeout(
                    f'timeout: no answer from {self.endpoint} within {timeout:g} s') from None
            except (httpx.HTTPError, OSError) as exc:
                error = BackendError(f'connection error to {self.endpoint}: '
                                     f'{type(exc).__name__}: {self._redact(str(exc))}')
                retry = True
            pause = self.backoff_s * 2 ** attempt
            if not retry or attempt >= self.retries or time.monotonic() + pause >= deadline:
                raise error
            attempt += 1
            time.sleep(pause)
        try:
            answer = json.loads(raw.decode('utf-8'))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise BackendError(f'malformed response: not JSON ({exc})') from None
        return _message_text(answer)

    def close(self) -> None:
        pass


class TransformersBackend:
    """A local Qwen2.5-VL run with transformers, loaded once, generation bounded in tokens.

    Build it with `from_pretrained(path_or_hub_id)` or from already-built objects: a
    Qwen2_5_VLForConditionalGeneration, a Qwen2-VL image processor and a tokenizer that
    knows the Qwen special tokens; `generation_kwargs` go to generate() (greedy by default).
    The prompt follows Qwen's chat format, each image a
    `<|vision_start|>` + `<|image_pad|>` * n + `<|vision_end|>` run.
    """

    name = 'transformers'
    SPECIAL = ('<|im_start|>', '<|im_end|>', '<|vision_start|>', '<|vision_end|>',
               '<|image_pad|>')

    def __init__(self, model: Any, image_processor: Any, tokenizer: Any,
                 max_new_tokens: int = 128, device: str | None = None,
                 generation_kwargs: dict[str, Any] | None = None) -> None:
        import torch

        self._torch = torch
        self.model = model.eval()
        self.image_processor = image_processor
        self.tokenizer = tokenizer
        self.max_new_tokens = int(max_new_tokens)
        self.generation_kwargs = dict(generation_kwargs or {})
        self.device = torch.device(device) if device else next(model.parameters()).device
        if self.device != next(model.parameters()).device:
            self.model.to(self.device)
        unk = tokenizer.unk_token_id
        for token in self.SPECIAL:
            tid = tokenizer.convert_tokens_to_ids(token)
            if tid is None or (unk is not None and tid == unk):
                raise VlmConfigError(f'the tokenizer has no {token} token: it is not a '
                                     'Qwen2.5-VL tokenizer')
        image_id = tokenizer.convert_tokens_to_ids('<|image_pad|>')
        if getattr(model.config, 'image_token_id', image_id) != image_id:
            raise VlmConfigError(
                f'tokenizer and model disagree on <|image_pad|> ({image_id} vs '
                f'{model.config.image_token_id}): load both from the same model directory')
        self.merge_size = int(getattr(image_processor, 'merge_size', 2))
        self._eos_id = tokenizer.convert_tokens_to_ids('<|im_end|>')
        pad = tokenizer.pad_token_id
        self._pad_id = pad if pad is not None else self._eos_id
        self._lock = threading.Lock()
        self.last_new_tokens = 0  # tokens generated by the last call

    @classmethod
    def from_pretrained(cls, name_or_path: str = DEFAULT_MODEL, device: str = 'cpu',
                        max_new_tokens: int = 128, max_pixels: int = 512 * 28 * 28,
                        dtype: str | None = None) -> TransformersBackend:
        """Load model, image processor and tokenizer from a local directory or the HF cache."""
        try:
            device = resolve_device(device, setting='VLM device')
        except DeviceError as exc:
            raise VlmConfigError(str(exc)) from None
        import torch
        from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
            Qwen2VLImageProcessorPil)

        local = os.path.isdir(os.path.expanduser(name_or_path))
        if not local and (name_or_path.startswith(('.', '/', '~'))
                          or name_or_path.count('/') > 1):
            raise VlmSetupError(f'VLM model directory {name_or_path!r} does not exist: pass '
                                'a directory holding a Qwen2.5-VL model (--vlm-model)')
        path = os.path.expanduser(name_or_path) if local else name_or_path
        if local and not os.path.isfile(os.path.join(path, 'config.json')):
            raise VlmSetupError(
                f'{name_or_path!r} holds no config.json: it is not a local model directory '
                '(it needs config.json, the safetensors weights, the tokenizer files and '
                'preprocessor_config.json)')
        torch_dtype = getattr(torch, dtype) if dtype else (
            torch.bfloat16 if device.startswith('cuda') else torch.float32)
        try:
            tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
            image_processor = Qwen2VLImageProcessorPil.from_pretrained(
                path, local_files_only=True, max_pixels=max_pixels)
            model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
                path, local_files_only=True, dtype=torch_dtype)
        except (OSError, ValueError) as exc:
            raise VlmSetupError(
                f'cannot load the Qwen2.5-VL model {name_or_path!r} offline ({exc}). '
                'Pass --vlm-model /path/to/a/local/model/directory (with config.json, the '
                'safetensors weights, tokenizer and preprocessor_config.json), or fill the '
                'Hugging Face cache on a machine with access: '
                f'huggingface-cli download {name_or_path}') from None
        return cls(model, image_processor, tokenizer, max_new_tokens=max_new_tokens,
                   device=device)

    def chat_text(self, prompt: Prompt, grid_thw: Any) -> str:
        """Qwen chat-format text, each image expanded to its number of merged patches."""
        pieces = [f'<|im_start|>system\n{prompt.system}<|im_end|>\n<|im_start|>user\n']
        i = 0
        for part in prompt.parts:
            if isinstance(part, str):
                pieces.append(part)
            else:
                n = int(grid_thw[i].prod()) // self.merge_size ** 2
                pieces.append('<|vision_start|>' + '<|image_pad|>' * n + '<|vision_end|>')
                i += 1
        pieces.append('<|im_end|>\n<|im_start|>assistant\n')
        return ''.join(pieces)

    def complete(self, prompt: Prompt, timeout: float) -> str:
        torch = self._torch
        images = [Image.fromarray(im, 'RGB') for im in prompt.images]
        start = time.monotonic()
        with self._lock:
            inputs: dict[str, Any] = {}
            grid = None
            if images:
                vision = self.image_processor(images=images, return_tensors='pt')
                grid = vision['image_grid_thw']
                inputs['pixel_values'] = vision['pixel_values'].to(
                    self.device, dtype=self.model.dtype)
                inputs['image_grid_thw'] = grid.to(self.device)
            enc = self.tokenizer(self.chat_text(prompt, grid), return_tensors='pt')
            input_ids = enc['input_ids'].to(self.device)
            with torch.inference_mode():
                out = self.model.generate(
                    input_ids=input_ids, attention_mask=enc['attention_mask'].to(self.device),
                    max_new_tokens=self.max_new_tokens, do_sample=False,
                    max_time=max(timeout - (time.monotonic() - start), 0.01),
                    pad_token_id=self._pad_id, eos_token_id=self._eos_id,
                    **self.generation_kwargs, **inputs)
        new_tokens = out[0, input_ids.shape[1]:]
        self.last_new_tokens = int(new_tokens.numel())
        if time.monotonic() - start >= timeout:
            raise BackendTimeout(f'timeout: generation stopped at {timeout:g} s')
        return self.tokenizer.decode(new_tokens, skip_special_tokens=True)

    def close(self) -> None:
        pass


def check_policy(timeout: float, on_error: str) -> None:
    """Raise VlmConfigError unless timeout > 0 and on_error is 'failure' or 'benign'."""
    if on_error not in ON_ERROR:
        raise VlmConfigError(f'VLM on_error must be one of {ON_ERROR}, got {on_error!r}')
    if not isinstance(timeout, (int, float)) or not timeout > 0:
        raise VlmConfigError(f'VLM timeout must be > 0 s, got {timeout!r}')


class SemanticFilter:
    """Judges anomalous frames with a backend; never raises for backend problems.

    Errors, timeouts and unparseable answers give the `on_error` verdict with ok=False and
    the reason in Verdict.error; counters record them. `clip_frames` > 1 sends that many
    camera frames up to the current one (from JudgeRequest.recent_rgb) as a short clip.
    `timeout` is a hard deadline on the
    whole judgement: the backend runs on a helper thread, and when the deadline passes the
    policy applies at once and the call is abandoned; an answer it gives later is
    discarded and counted in `late`.
    """

    def __init__(self, backend: Backend, timeout: float = 10.0,
                 on_error: str = 'failure', clip_frames: int = 1) -> None:
        check_policy(timeout, on_error)
        if int(clip_frames) < 1:
            raise VlmConfigError(f'VLM clip_frames must be >= 1, got {clip_frames!r}')
        self.backend = backend
        self.timeout = float(timeout)
        self.on_error = on_error
        self.clip_frames = int(clip_frames)
        self.calls = 0
        self.errors = 0
        self.abandoned = 0  # calls still running when their deadline passed
        self.late = 0       # of those, answers that came after the deadline (discarded)
        self._count_lock = threading.Lock()

    @property
    def name(self) -> str:
        return self.backend.name

    def judge(self, req: JudgeRequest) -> Verdict:
        """Ask whether the anomalous frame in `req` is a failure (bad images raise ValueError)."""
        return self.ask(build_judge_prompt(req, clip_frames=self.clip_frames))

    def _call(self, prompt: Prompt) -> str:
        """backend.complete(prompt) under the hard deadline; raises BackendTimeout after it."""
        box: dict[str, Any] = {}
        done = threading.Event()
        abandoned = threading.Event()

        def run() -> None:
            try:
                box['text'] = self.backend.complete(prompt, self.timeout)
            except BaseException as exc:  # handed to the caller's thread
                box['error'] = exc
            done.set()
            if abandoned.is_set() and 'text' in box:
                with self._count_lock:
                    self.late += 1
                _log.warning('VLM answer came after its %g s deadline: discarded',
                             self.timeout)

        thread = threading.Thread(target=run, name='vlm-call', daemon=True)
        thread.start()
        if not done.wait(self.timeout):
            abandoned.set()
            if not done.is_set():
                with self._count_lock:
                    self.abandoned += 1
                raise BackendTimeout(f'timeout: no verdict within the {self.timeout:g} s '
                                     'deadline (call abandoned; a late answer is discarded)')
        if 'error' in box:
            raise box['error']
        return box['text']

    def ask(self, prompt: Prompt) -> Verdict:
        """Send any prompt (e.g. the VLM-only baseline's) and parse the answer."""
        start = time.monotonic()
        raw = ''
        error: str | None = None
        try:
            raw = self._call(prompt)
            answer = parse_answer(raw)
        except UnparseableAnswerError as exc:
            error = f'unparseable answer: {exc}'
        except BackendError as exc:
            error = str(exc)
        except Exception as exc:  # a backend bug must not take the monitor down
            error = f'backend error: {type(exc).__name__}: {exc}'
        latency = time.monotonic() - start
        with self._count_lock:
            self.calls += 1
            self.errors += error is not None
        if error is not None:
            return Verdict(self.on_error, f'{error} (policy: {self.on_error})', self.name,
                           ok=False, error=error, raw_text=raw, latency_s=latency)
        return Verdict(answer.verdict, answer.explanation, self.name, ok=True, raw_text=raw,
                       latency_s=latency, difference=answer.difference)

    def close(self) -> None:
        self.backend.close()


def build_filter(backend: str = 'none', url: str | None = None, model: str | None = None,
                 timeout: float = 10.0, on_error: str = 'failure',
                 api_key_env: str = 'OPENAI_API_KEY', max_new_tokens: int = 128,
                 device: str = 'cpu', retries: int = 1, *, fixed_verdict: str = 'failure',
                 fixed_delay_s: float = 0.0, response_format: str = 'auto',
                 clip_frames: int = 1) -> SemanticFilter:
    """Build a SemanticFilter by backend name ('none', 'openai', 'transformers', 'fixed').

    openai: `url` is the server's base URL, with or without /v1 (default
    http://localhost:8000/v1), `model` the served model name. transformers: `model` is a
    local directory or a hub id already in the Hugging Face cache. fixed: answers
    `fixed_verdict` after `fixed_delay_s` seconds (for tests and dry runs).
    `response_format` (openai) is one of RESPONSE_FORMATS; `clip_frames` see SemanticFilter.
    """
    check_policy(timeout, on_error)
    if backend == 'none':
        impl: Backend = NoneBackend()
    elif backend == 'fixed':
        impl = FixedBackend(fixed_verdict, fixed_delay_s)
    elif backend == 'openai':
        impl = OpenAIBackend(url or DEFAULT_URL, model or DEFAULT_MODEL, api_key_env,
                             max_tokens=max_new_tokens, retries=retries,
                             response_format=response_format)
    elif backend == 'transformers':
        impl = TransformersBackend.from_pretrained(model or DEFAULT_MODEL, device=device,
                                                   max_new_tokens=max_new_tokens)
    else:
        raise VlmConfigError(f'unknown VLM backend {backend!r}: use one of {BACKENDS}')
    return SemanticFilter(impl, timeout=timeout, on_error=on_error, clip_frames=clip_frames)


# name, default, description: the node declares vlm.<name>; the CLI has --vlm-<name>.
VLM_PARAMETERS: tuple[tuple[str, Any, str], ...] = (
    ('backend', 'none', 'semantic filter: none (every anomaly is a failure), openai, '
     'transformers, or fixed (a canned answer, for tests)'),
    ('url', '', f'openai: server base URL, with or without /v1 (default {DEFAULT_URL})'),
    ('model', '', f'openai: served model name; transformers: local directory or cached hub '
     f'id (default {DEFAULT_MODEL})'),
    ('timeout', 10.0, 'seconds one judgement may take, retries included'),
    ('on_error', 'failure', 'verdict on error, timeout or unparseable answer: failure|benign'),
    ('max_new_tokens', 128, 'longest answer, in tokens'),
    ('device', 'cpu', 'transformers: cpu, cuda, cuda:N or auto'),
    ('api_key_env', 'OPENAI_API_KEY', 'openai: environment variable holding the API key'),
    ('min_consecutive', 1, 'anomalous frames in a row before the VLM is asked'),
    ('cooldown', 5.0, 'seconds after a VLM call before the next one'),
    ('response_format', 'auto', 'openai: structured output; auto (the JSON schema, dropped '
     'if the server refuses it), json_schema, json_object or none'),
    ('clip_frames', 1, 'camera frames up to the current one sent as a clip (1: the current '
     'frame only); dropped if the server refuses several images'),
    ('fixed_verdict', 'failure', 'fixed: the answer given'),
    ('fixed_delay', 0.0, 'fixed: seconds before answering'),
)


def filter_from_config(cfg: Mapping[str, Any]) -> SemanticFilter:
    """Build a filter from VLM_PARAMETERS names (node parameters); '' means the default."""
    known = {name for name, _, _ in VLM_PARAMETERS}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise VlmConfigError(f'unknown VLM setting(s) {unknown}: known are {sorted(known)}')
    values = {name: default for name, default, _ in VLM_PARAMETERS}
    values.update({k: v for k, v in cfg.items() if v is not None})
    return build_filter(
        str(values['backend']), url=values['url'] or None, model=values['model'] or None,
        timeout=float(values['timeout']), on_error=str(values['on_error']),
        api_key_env=str(values['api_key_env']), max_new_tokens=int(values['max_new_tokens']),
        device=str(values['device']), fixed_verdict=str(values['fixed_verdict']),
        fixed_delay_s=float(values['fixed_delay']),
        response_format=str(values['response_format']),
        clip_frames=int(values['clip_frames']))
