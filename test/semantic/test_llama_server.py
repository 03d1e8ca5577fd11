"""The openai backend against a real OpenAI-compatible server: llama-cpp-python's.

llama-cpp-python is an sdist (about 7 minutes to build on 2 cores), so it lives in its own
virtualenv, as a VLM server would on its own machine: `bash scripts/llama_server_venv.sh`
makes `.venv-llama/` (or point FIDEL_LLAMA_PYTHON at a Python that has
`llama-cpp-python[server]` and `gguf`). Without one the test is skipped.

No GGUF model can be downloaded here: the test writes a tiny random llama-architecture model
(test/llama_tiny_model.py). The build has no vision tower (no mmproj model can be made
offline), so the server takes the OpenAI image parts of the request but its chatml template
passes only text to the model: what is checked end to end is the request format, the
structured-output negotiation (the real server refuses response_format json_schema with a
422 and enforces {"type": "json_object", "schema": ...} by a grammar) and the parse.
"""

import json
import os
from pathlib import Path
import socket
import subprocess
import time
import urllib.request

import numpy as np
import pytest

from fidel_ros.semantic import build_filter, JudgeRequest

REPO = Path(__file__).resolve().parents[2]


def server_python() -> str | None:
    candidates = [os.environ.get('FIDEL_LLAMA_PYTHON'), str(REPO / '.venv-llama/bin/python')]
    for python in candidates:
        if python and Path(python).is_file() and subprocess.run(
                [python, '-c', 'import llama_cpp.server, gguf'], capture_output=True,
                timeout=60).returncode == 0:
            return python
    return None


@pytest.fixture(scope='module')
def llama_server(tmp_path_factory):
    python = server_python()
    if python is None:
        pytest.skip('no llama-cpp-python server: run scripts/llama_server_venv.sh (builds '
                    'llama-cpp-python[server] from source, ~7 min) or set FIDEL_LLAMA_PYTHON')
    folder = tmp_path_factory.mktemp('llama')
    model = folder / 'tiny.gguf'
    subprocess.run([python, str(REPO / 'test' / 'llama_tiny_model.py'), str(model)],
                   check=True, timeout=120)
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if 'proxy' not in k.lower()}
    log = (folder / 'server.log').open('w')
    process = subprocess.Popen(
        [python, '-m', 'llama_cpp.server', '--model', str(model), '--model_alias', 'tiny',
         '--chat_format', 'chatml', '--n_ctx', '8192', '--host', '127.0.0.1',
         '--port', str(port), '--n_threads', '1'], stdout=log, stderr=subprocess.STDOUT,
        env=env)
    url = f'http://127.0.0.1:{port}/v1'
    deadline = time.monotonic() + 120
    while True:
        try:
            with urllib.request.urlopen(f'{url}/models', timeout=2) as resp:
                models = json.loads(resp.read())
            break
        except OSError:
            if process.poll() is not None or time.monotonic() > deadline:
                process.kill()
                tail = (folder / 'server.log').read_text()[-2000:]
                pytest.fail(f'llama_cpp.server did not start: {tail}')
            time.sleep(0.5)
    yield url, models
    process.terminate()
    process.wait(timeout=30)
    log.close()


def test_real_server_structured_verdict(llama_server, monkeypatch):
    for name in ('http_proxy', 'HTTP_PROXY', 'no_proxy', 'NO_PROXY'):
        monkeypatch.delenv(name, raising=False)
    url, models = llama_server
    assert [m['id'] for m in models['data']] == ['tiny']
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(5)]
    f = build_filter('openai', url=url, model='tiny', timeout=120, max_new_tokens=256,
                     clip_frames=3)
    verdict = f.judge(JudgeRequest('put the block in the bowl', images[0], images[1],
                                   images[2], recent_rgb=images[3:]))
    # a random model answers in the schema because the server enforces it by a grammar
    assert verdict.ok, (verdict.error, verdict.raw_text[:300])
    answer = json.loads(verdict.raw_text, strict=False)
    assert list(answer) == ['difference', 'verdict', 'explanation']
    assert verdict.verdict in ('failure', 'benign')
    assert verdict.difference == answer['difference'].strip()
    # the real server refused OpenAI's json_schema (422) and took llama-cpp-python's form
    assert f.backend.structured_output == 'json_object+schema'
    assert f.backend.structured_confirmed and f.backend.clip_supported is True


def test_real_server_without_structured_output_is_garbled(llama_server, monkeypatch):
    """The same model without response_format: what made the answer parse was the server."""
    for name in ('http_proxy', 'HTTP_PROXY', 'no_proxy', 'NO_PROXY'):
        monkeypatch.delenv(name, raising=False)
    url, _ = llama_server
    image = np.zeros((48, 64, 3), np.uint8)
    f = build_filter('openai', url=url, model='tiny', timeout=120, max_new_tokens=32,
                     response_format='none', on_error='benign')
    verdict = f.judge(JudgeRequest('put the block in the bowl', image, image, image))
    assert (verdict.verdict, verdict.ok) == ('benign', False)
    assert verdict.error.startswith('unparseable') and verdict.raw_text.startswith('""')
