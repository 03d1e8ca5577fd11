"""Size and latency of a semantic-filter request with and without a clip of frames.

The request goes, through the real openai backend, to a local OpenAI-compatible stand-in on
127.0.0.1 that reads the body, parses it and decodes every image (what a server does before
its model runs); the model's own time is not part of it. `--url` sends to a running server
instead. Frames are toy renders at the camera size given.

    nice -n 10 python -m benchmarks.vlm_request --size 480 640 --calls 20
"""

from __future__ import annotations

import argparse
import base64
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
import io
import json
import statistics
import sys
import threading
import time
from typing import Sequence

from PIL import Image

from fidel_ros.semantic import build_filter, build_judge_prompt, JudgeRequest, OpenAIBackend
from fidel_ros.sim.toy import make_episode

ANSWER = json.dumps({'choices': [{'message': {'content': json.dumps(
    {'difference': 'none', 'verdict': 'benign', 'explanation': 'stand-in'})}}]}).encode()


class _Handler(BaseHTTPRequestHandler):
    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers['Content-Length'])))
        for part in body['messages'][1]['content']:
            if part['type'] == 'image_url':
                data = base64.b64decode(part['image_url']['url'].split(',', 1)[1])
                Image.open(io.BytesIO(data)).convert('RGB')
        self.send_response(200)
        self.send_header('Content-Type', 'application/json')
        self.send_header('Content-Length', str(len(ANSWER)))
        self.end_headers()
        self.wfile.write(ANSWER)

    def log_message(self, *args: object) -> None:
        pass


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--size', type=int, nargs=2, default=[480, 640], metavar=('H', 'W'))
    parser.add_argument('--calls', type=int, default=20)
    parser.add_argument('--url', default=None,
                        help='a running OpenAI-compatible server instead of the stand-in')
    parser.add_argument('--model', default='stand-in')
    args = parser.parse_args(argv)
    frames = make_episode(0, n_frames=8, size=tuple(args.size)).frames
    server = ThreadingHTTPServer(('127.0.0.1', 0), _Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = args.url or f'http://127.0.0.1:{server.server_address[1]}/v1'
    print('| clip_frames | images | request body (kB) | latency p50 (ms) | p95 (ms) |')
    print('|---|---|---|---|---|')
    for clip in (1, 3, 5):
        semantic = build_filter('openai', url=url, model=args.model, timeout=60.0,
                                clip_frames=clip)
        request = JudgeRequest('pick up the block', frames[0], frames[7], frames[7],
                               recent_rgb=list(frames[2:7]))
        prompt = build_judge_prompt(request, clip_frames=clip)
        assert isinstance(semantic.backend, OpenAIBackend)
        size = len(json.dumps(semantic.backend.request_body(prompt)).encode())
        semantic.judge(request)  # settles the structured-output form the server takes
        latencies = []
        for _ in range(args.calls):
            start = time.perf_counter()
            verdict = semantic.judge(request)
            latencies.append((time.perf_counter() - start) * 1e3)
            assert verdict.ok, verdict.error
        latencies.sort()
        p95 = latencies[min(len(latencies) - 1, int(0.95 * len(latencies)))]
        print(f'| {clip} | {len(prompt.images)} | {size / 1e3:.0f} | '
              f'{statistics.median(latencies):.1f} | {p95:.1f} |')
    server.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
