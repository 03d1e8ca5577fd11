"""Difference first, structured output and clips, against OpenAI-compatible servers on
127.0.0.1 that behave as vLLM, llama-cpp-python, older servers and image-limited ones do."""

import json
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
import threading

import numpy as np
import pytest

from fidel_ros.semantic import (build_filter, build_judge_prompt, JUDGE_SCHEMA, JudgeRequest,
                                parse_answer, SYSTEM_PROMPT)

TASK = 'put the green block in the bowl'
MODEL = 'served-vlm'


def completion(content: str) -> bytes:
    return json.dumps({'id': 'c1', 'object': 'chat.completion', 'model': MODEL,
                       'choices': [{'index': 0, 'finish_reason': 'stop',
                                    'message': {'role': 'assistant', 'content': content}}]
                       }).encode()


def conforms(answer: dict, schema: dict) -> bool:
    """The subset of JSON schema the judge's schema uses: object, string, enum, required."""
    if set(answer) - set(schema['properties']) and not schema.get('additionalProperties', 1):
        return False
    if any(k not in answer for k in schema['required']):
        return False
    for key, spec in schema['properties'].items():
        if key in answer and (not isinstance(answer[key], str)
                              or answer[key] not in spec.get('enum', [answer[key]])):
            return False
    return True


def images_in(body: dict) -> int:
    return sum(p['type'] == 'image_url' for p in body['messages'][1]['content'])


class Server:
    """``behaviour(body) -> (status, payload)`` decides each answer; requests are kept."""

    def __init__(self, behaviour):
        self.requests = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers['Content-Length'])))
                outer.requests.append(body)
                status, payload = behaviour(body)
                self.send_response(status)
                self.send_header('Content-Type', 'application/json')
                self.send_header('Content-Length', str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(('127.0.0.1', 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f'http://127.0.0.1:{self.httpd.server_address[1]}/v1'
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    for name in ('http_proxy', 'HTTP_PROXY', 'https_proxy', 'HTTPS_PROXY', 'all_proxy',
                 'ALL_PROXY'):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def serve():
    servers = []

    def start(behaviour):
        servers.append(Server(behaviour))
        return servers[-1]
    yield start
    for server in servers:
        server.close()


ANSWER = {'difference': 'the block lies on the table left of the bowl, not in the gripper',
          'verdict': 'failure', 'explanation': 'the block was dropped'}


def vllm_like(body):
    """Enforces json_schema as vLLM's guided decoding does: the answer follows the schema."""
    fmt = body.get('response_format') or {}
    if fmt.get('type') != 'json_schema':
        return 200, completion('Verdict: failure')
    assert fmt['json_schema']['schema'] == JUDGE_SCHEMA
    assert conforms(ANSWER, fmt['json_schema']['schema'])
    return 200, completion(json.dumps(ANSWER))


def request(n_recent: int = 0) -> JudgeRequest:
    rng = np.random.default_rng(0)
    image = [rng.integers(0, 256, (30, 40, 3), dtype=np.uint8) for _ in range(3 + n_recent)]
    return JudgeRequest(TASK, image[0], image[1], image[2], recent_rgb=image[3:])


def make(server, **kw):
    return build_filter('openai', url=server.url, model=MODEL, timeout=5.0, **kw)


def test_prompt_asks_for_the_difference_before_the_verdict():
    assert SYSTEM_PROMPT.index('"difference"') < SYSTEM_PROMPT.index('"verdict"')
    assert list(JUDGE_SCHEMA['properties']) == ['difference', 'verdict', 'explanation']
    prompt = build_judge_prompt(request())
    assert prompt.schema is JUDGE_SCHEMA
    assert prompt.text.index('describe what differs') < prompt.text.index('failing')


def test_json_schema_answer_keeps_the_difference(serve):
    server = serve(vllm_like)
    f = make(server)
    verdict = f.judge(request())
    assert (verdict.verdict, verdict.ok) == ('failure', True)
    assert verdict.difference == ANSWER['difference']
    body = server.requests[0]
    assert body['response_format']['type'] == 'json_schema'
    assert body['response_format']['json_schema']['strict'] is True
    assert f.backend.structured_confirmed


def test_server_without_response_format_falls_back_once_and_remembers(serve):
    def old_server(body):
        if 'response_format' in body:
            return 400, b'{"object": "error", "message": "response_format is not supported"}'
        return 200, completion('Difference: the mug is gone from the table.\n'
                               'Verdict: benign - the task can go on')
    server = serve(old_server)
    f = make(server)
    first = f.judge(request())
    assert (first.verdict, first.ok, first.difference) == \
        ('benign', True, 'the mug is gone from the table.')
    kinds = [(b.get('response_format') or {}).get('type') for b in server.requests]
    # json_schema refused, then the llama-cpp-python form refused, then plain
    assert kinds == ['json_schema', 'json_object', None]
    second = f.judge(request())
    assert second.ok and len(server.requests) == 4
    assert 'response_format' not in server.requests[-1]
    assert f.backend.structured_output == 'none'


def test_llama_cpp_python_style_schema(serve):
    """llama-cpp-python's server validates response_format.type as text|json_object (422)
    and takes the schema beside it."""
    def llama_like(body):
        fmt = body.get('response_format') or {}
        if fmt.get('type') not in (None, 'text', 'json_object'):
            return 422, json.dumps({'detail': [{
                'type': 'literal_error', 'loc': ['body', 'response_format', 'type'],
                'msg': "Input should be 'text' or 'json_object'"}]}).encode()
        assert fmt == {'type': 'json_object', 'schema': JUDGE_SCHEMA}
        return 200, completion(json.dumps(ANSWER))
    server = serve(llama_like)
    f = make(server)
    assert f.judge(request()).difference == ANSWER['difference']
    assert f.judge(request()).ok
    assert len(server.requests) == 3
    assert f.backend.structured_output == 'json_object+schema'


def test_required_json_schema_does_not_fall_back(serve):
    server = serve(lambda body: (400, b'{"message": "json_schema is not supported"}'))
    verdict = make(server, response_format='json_schema', on_error='failure').judge(request())
    assert (verdict.verdict, verdict.ok) == ('failure', False)
    assert 'HTTP 400' in verdict.error and len(server.requests) == 1


def test_unrelated_400_is_not_a_fallback(serve):
    server = serve(lambda body: (400, b'{"message": "model not found"}'))
    verdict = make(server).judge(request())
    assert not verdict.ok and len(server.requests) == 1


def test_clip_of_frames_and_an_image_limited_server(serve):
    def limited(body):
        if images_in(body) > 3:
            return 400, (b'{"object": "error", "message": "At most 3 image(s) may be '
                         b'provided in one request."}')
        return vllm_like(body)
    server = serve(limited)
    f = make(server, clip_frames=3)
    verdict = f.judge(request(n_recent=4))
    assert verdict.ok and verdict.difference == ANSWER['difference']
    assert [images_in(b) for b in server.requests] == [5, 3]
    texts = ' '.join(p['text'] for p in server.requests[0]['messages'][1]['content']
                     if p['type'] == 'text')
    assert '2 frame(s) before' in texts and '1 frame(s) before' in texts
    assert f.judge(request(n_recent=4)).ok
    assert [images_in(b) for b in server.requests] == [5, 3, 3]
    assert f.backend.clip_supported is False


def test_clip_sent_where_the_server_takes_it(serve):
    server = serve(vllm_like)
    f = make(server, clip_frames=3)
    assert f.judge(request(n_recent=1)).ok  # only one earlier frame yet
    assert f.judge(request(n_recent=5)).ok
    assert [images_in(b) for b in server.requests] == [4, 5]
    assert f.backend.clip_supported is True


@pytest.mark.parametrize('text, verdict, difference', [
    (json.dumps(ANSWER), 'failure', ANSWER['difference']),
    ('{"verdict": "benign", "explanation": "ok"}', 'benign', ''),
    ('Difference: lighting is warmer.\nVerdict: benign', 'benign', 'lighting is warmer.'),
    ('**Difference:** the cup moved right. **Verdict:** failure - spilled', 'failure',
     'the cup moved right.'),
    ('{"difference": "a\tb\nc", "verdict": "failure", "explanation": ""}', 'failure',
     'a\tb\nc'),
])
def test_parse_answer_with_difference(text, verdict, difference):
    answer = parse_answer(text)
    assert (answer.verdict, answer.difference) == (verdict, difference)


@pytest.mark.parametrize('text', [
    'Difference: the block fell.',                     # no verdict after the difference
    'Difference: x\nVerdict: failure, or maybe benign',
    '{"difference": 3, "verdict": "failure"}',
])
def test_parse_answer_refuses(text):
    from fidel_ros.semantic import UnparseableAnswerError
    with pytest.raises(UnparseableAnswerError):
        parse_answer(text)
