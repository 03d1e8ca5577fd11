"""The openai backend against a real OpenAI-compatible HTTP server on localhost."""

import base64
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
import io
import json
import socket
import threading

import numpy as np
from PIL import Image
import pytest

from fidel_ros.semantic import JudgeRequest, build_filter

TASK = 'put the green block in the bowl'
MODEL = 'qwen2.5-vl-test'


def check_request(body: dict, headers) -> list[str]:
    """What is wrong with a chat-completions request, as an OpenAI-compatible server sees it."""
    problems = []
    if body.get('model') != MODEL:
        problems.append(f'model {body.get("model")!r}')
    if body.get('temperature') != 0 or not isinstance(body.get('max_tokens'), int):
        problems.append('temperature/max_tokens')
    messages = body.get('messages', [])
    if [m.get('role') for m in messages] != ['system', 'user']:
        return problems + ['roles']
    content = messages[1]['content']
    texts = ' '.join(p['text'] for p in content if p['type'] == 'text')
    urls = [p['image_url']['url'] for p in content if p['type'] == 'image_url']
    if TASK not in texts:
        problems.append('task text missing')
    if not all(w in texts for w in ('reference', 'current', 'heatmap')):
        problems.append('image labels missing')
    if len(urls) != 3:
        problems.append(f'{len(urls)} images')
    for url in urls:
        prefix = 'data:image/jpeg;base64,'
        if not url.startswith(prefix):
            problems.append('not a JPEG data URL')
            continue
        image = Image.open(io.BytesIO(base64.b64decode(url[len(prefix):])))
        if image.format != 'JPEG' or image.size != (40, 30):
            problems.append(f'image {image.format} {image.size}')
    if headers.get('Authorization') not in (None, 'Bearer sk-test'):
        problems.append('authorization')
    return problems


class Server:
    """A threaded HTTP server whose answer the test sets: (status, body bytes, delay_s)."""

    def __init__(self):
        self.requests = []
        self.answer = (200, b'', 0.0)
        self.stop_delay = threading.Event()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                data = self.rfile.read(int(self.headers['Content-Length']))
                body = json.loads(data)
                outer.requests.append({'path': self.path, 'body': body,
                                       'problems': check_request(body, self.headers),
                                       'auth': self.headers.get('Authorization')})
                status, payload, delay = outer.answer
                if delay:
                    outer.stop_delay.wait(delay)
                try:
                    self.send_response(status)
                    self.send_header('Content-Type', 'application/json')
                    self.send_header('Content-Length', str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except OSError:
                    pass

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(('127.0.0.1', 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f'http://127.0.0.1:{self.httpd.server_address[1]}'
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.stop_delay.set()
        self.httpd.shutdown()
        self.httpd.server_close()


def completion(content: str) -> bytes:
    return json.dumps({'id': 'c1', 'object': 'chat.completion', 'model': MODEL,
                       'choices': [{'index': 0, 'finish_reason': 'stop',
                                    'message': {'role': 'assistant', 'content': content}}]
                       }).encode()


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    """urllib honours *_proxy variables: keep a CI proxy away from 127.0.0.1."""
    for name in ('http_proxy', 'HTTP_PROXY', 'https_proxy', 'HTTPS_PROXY', 'all_proxy',
                 'ALL_PROXY'):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def server():
    s = Server()
    yield s
    s.close()


def request() -> JudgeRequest:
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (30, 40, 3), dtype=np.uint8) for _ in range(3)]
    return JudgeRequest(TASK, *images, frame_index=7, stamp_ns=123, score=4.2)


def make(server, **kw):
    return build_filter('openai', url=kw.pop('url', server.url + '/v1'), model=MODEL, **kw)


def test_valid_answer(server, monkeypatch):
    monkeypatch.setenv('OPENAI_API_KEY', 'sk-test')
    server.answer = (200, completion('{"verdict": "failure", "explanation": "dropped"}'), 0)
    v = make(server, timeout=5.0).judge(request())
    assert (v.verdict, v.explanation, v.ok, v.error, v.backend) == \
        ('failure', 'dropped', True, None, 'openai')
    assert len(server.requests) == 1
    req = server.requests[0]
    assert req['problems'] == []
    assert req['path'] == '/v1/chat/completions'
    assert req['auth'] == 'Bearer sk-test'
    # structured output by default; test_semantic_structured.py covers fallbacks
    assert req['body']['response_format']['type'] == 'json_schema'


def test_url_without_v1_and_no_key(server, monkeypatch):
    monkeypatch.delenv('OPENAI_API_KEY', raising=False)
    server.answer = (200, completion('```json\n{"verdict": "benign", "explanation": "ok"}\n```'),
                     0)
    v = make(server, url=server.url, timeout=5.0).judge(request())
    assert (v.verdict, v.ok) == ('benign', True)
    assert server.requests[0]['path'] == '/v1/chat/completions'
    assert server.requests[0]['auth'] is None


@pytest.mark.parametrize('on_error', ['failure', 'benign'])
def test_http_500_is_retried_then_policy(server, on_error):
    server.answer = (500, b'{"error": "out of memory"}', 0)
    v = make(server, timeout=5.0, retries=1, on_error=on_error).judge(request())
    assert (v.verdict, v.ok) == (on_error, False)
    assert 'HTTP 500' in v.error and 'out of memory' in v.error
    assert len(server.requests) == 2


def test_http_400_is_not_retried(server):
    server.answer = (400, b'{"error": "bad model"}', 0)
    v = make(server, timeout=5.0, retries=3).judge(request())
    assert (v.verdict, v.ok) == ('failure', False)
    assert 'HTTP 400' in v.error
    assert len(server.requests) == 1


@pytest.mark.parametrize('on_error', ['failure', 'benign'])
def test_timeout(server, on_error):
    server.answer = (200, completion('{"verdict": "benign"}'), 3.0)
    v = make(server, timeout=0.3, on_error=on_error).judge(request())
    assert (v.verdict, v.ok) == (on_error, False)
    assert 'timeout' in v.error
    assert v.latency_s < 2.0


@pytest.mark.parametrize('payload, reason', [
    (b'<html>502 bad gateway</html>', 'malformed response: not JSON'),
    (b'{"object": "chat.completion"}', 'malformed response: no choices'),
    (b'{"choices": [{"message": {"content": 12}}]}', 'malformed response'),
])
def test_malformed_json(server, payload, reason):
    server.answer = (200, payload, 0)
    v = make(server, timeout=5.0).judge(request())
    assert (v.verdict, v.ok) == ('failure', False)
    assert reason in v.error


def test_unparseable_model_text(server):
    server.answer = (200, completion('The image shows a robot arm.'), 0)
    v = make(server, timeout=5.0, on_error='benign').judge(request())
    assert (v.verdict, v.ok) == ('benign', False)
    assert v.error.startswith('unparseable')
    assert v.raw_text == 'The image shows a robot arm.'


@pytest.mark.parametrize('on_error', ['failure', 'benign'])
def test_connection_refused(on_error):
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    f = build_filter('openai', url=f'http://127.0.0.1:{port}', model=MODEL, timeout=5.0,
                     retries=1, on_error=on_error)
    v = f.judge(request())
    assert (v.verdict, v.ok) == (on_error, False)
    assert 'connection error' in v.error
    assert f.errors == 1


def test_server_that_hangs_up_or_speaks_no_http():
    """A peer that closes at once, then one that answers garbage: both retried, then policy."""
    listener = socket.socket()
    listener.bind(('127.0.0.1', 0))
    listener.listen(4)
    accepted = []

    def serve():
        for reply in (b'', b'garbage\r\n\r\n'):
            conn, _ = listener.accept()
            conn.recv(65536)
            accepted.append(reply)
            if reply:
                conn.sendall(reply)
            conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        f = build_filter('openai', url=f'http://127.0.0.1:{listener.getsockname()[1]}/v1',
                         model=MODEL, timeout=5.0, retries=1)
        v = f.judge(request())
        assert (v.verdict, v.ok) == ('failure', False)
        assert 'connection error' in v.error
        assert len(accepted) == 2
    finally:
        thread.join(2)
        listener.close()
