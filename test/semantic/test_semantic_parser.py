"""Parser, prompt building, the none/fixed backends, config helpers and the baseline."""

import numpy as np
import pytest

from fidel_ros.semantic import (FixedBackend, InvalidRequestError, JudgeRequest,
                                UnparseableAnswerError, VlmConfigError, VlmOnlyBaseline,
                                VlmSetupError, build_filter, build_judge_prompt,
                                chat_completions_url, parse_verdict, SemanticFilter)


def rgb(h=8, w=10, value=0):
    return np.full((h, w, 3), value, np.uint8)


@pytest.mark.parametrize('text, verdict, explanation', [
    ('{"verdict": "failure", "explanation": "the cube fell"}', 'failure', 'the cube fell'),
    ('  {"verdict": "BENIGN", "explanation": "a shadow"}\n', 'benign', 'a shadow'),
    ('{"verdict": "benign"}', 'benign', ''),
    ('Here it is:\n```json\n{"verdict": "failure", "explanation": "gripper empty"}\n```',
     'failure', 'gripper empty'),
    ('```\n{"verdict": "benign", "explanation": "ok"}\n```', 'benign', 'ok'),
    ('failure: the object slipped out of the gripper', 'failure',
     'the object slipped out of the gripper'),
    ('Benign - only the lighting changed', 'benign', 'only the lighting changed'),
    ('**Failure**. The drawer is still closed.', 'failure', 'The drawer is still closed.'),
    ('Verdict: benign. A person walked by.', 'benign', 'A person walked by.'),
    ('FAILURE', 'failure', ''),
])
def test_accepted_answers(text, verdict, explanation):
    assert parse_verdict(text) == (verdict, explanation)


@pytest.mark.parametrize('text, reason', [
    ('', 'empty'),
    ('   \n', 'empty'),
    (None, 'empty'),
    ('failure: no wait, it is benign', 'contradictory'),
    ('Benign, not a failure', 'contradictory'),
    ('```json\n{"verdict": "failure"}\n```\n```json\n{"verdict": "benign"}\n```',
     'contradictory'),
    ('{"verdict": "maybe", "explanation": "unsure"}', 'verdict must be'),
    ('{"verdict": "failure", "explanation": "x"} trailing words', 'invalid JSON'),
    ('{"explanation": "no verdict"}', 'no "verdict"'),
    ('{"verdict": "failure", "explanation": 3}', 'not a string'),
    ('```json\n{not json}\n```', 'invalid JSON'),
    ('I think the robot might be failing.', 'no JSON'),
    ('The task failed.', 'no JSON'),
    ('failures happen', 'no JSON'),
    ('qz1 x#\x00 random tokens', 'no JSON'),
])
def test_unparseable_answers(text, reason):
    with pytest.raises(UnparseableAnswerError, match=reason):
        parse_verdict(text)


def test_judge_prompt_labels_three_images_in_order():
    ref, cur, heat = rgb(value=1), rgb(value=2), rgb(value=3)
    prompt = build_judge_prompt(JudgeRequest('stack the red cube', ref, cur, heat))
    assert [int(im[0, 0, 0]) for im in prompt.images] == [1, 2, 3]
    assert 'stack the red cube' in prompt.text
    labels = [p for p in prompt.parts[:-1] if isinstance(p, str) and 'Image' in p]
    assert ['reference' in labels[0], 'current' in labels[1], 'heatmap' in labels[2]] == \
        [True, True, True]
    assert '"verdict"' in prompt.system


def test_judge_prompt_without_reference_or_heatmap():
    prompt = build_judge_prompt(JudgeRequest('open the drawer', None, rgb()))
    assert len(prompt.images) == 1
    assert 'Image 1, current' in prompt.text


@pytest.mark.parametrize('req, what', [
    (JudgeRequest('', rgb(), rgb()), 'task description'),
    (JudgeRequest('t', rgb(), np.zeros((8, 10), np.uint8)), 'current_rgb'),
    (JudgeRequest('t', rgb(), rgb(), np.zeros((8, 10, 3), np.float32)), 'heatmap_rgb'),
    (JudgeRequest('t', [1, 2], rgb()), 'reference_rgb'),
])
def test_bad_requests_raise_clear_errors(req, what):
    with pytest.raises(InvalidRequestError, match=what):
        build_judge_prompt(req)


def test_none_backend_says_failure():
    f = build_filter('none')
    v = f.judge(JudgeRequest('pick', rgb(), rgb(), rgb()))
    assert (v.verdict, v.ok, v.error, v.backend) == ('failure', True, None, 'none')


def test_fixed_backend_answers_and_times_out():
    f = build_filter('fixed', fixed_verdict='benign', fixed_delay_s=0.05, timeout=1.0)
    v = f.judge(JudgeRequest('pick', rgb(), rgb(), rgb()))
    assert (v.verdict, v.ok) == ('benign', True)
    assert v.latency_s >= 0.05
    slow = SemanticFilter(FixedBackend('benign', delay_s=5.0), timeout=0.1)
    v = slow.judge(JudgeRequest('pick', rgb(), rgb(), rgb()))
    assert (v.verdict, v.ok) == ('failure', False)
    assert 'timeout' in v.error
    assert v.latency_s < 2.5  # the 0.1 s timeout, not the 5 s delay
    assert (slow.calls, slow.errors) == (1, 1)


def test_fixed_backend_unparseable_text_applies_benign_policy():
    f = SemanticFilter(FixedBackend(text='hmm, hard to say'), on_error='benign')
    v = f.judge(JudgeRequest('pick', rgb(), rgb(), rgb()))
    assert (v.verdict, v.ok) == ('benign', False)
    assert v.error.startswith('unparseable')
    assert v.raw_text == 'hmm, hard to say'


@pytest.mark.parametrize('kwargs, match', [
    ({'backend': 'gpt'}, 'unknown VLM backend'),
    ({'backend': 'none', 'on_error': 'ignore'}, 'on_error'),
    ({'backend': 'none', 'timeout': 0}, 'timeout'),
    ({'backend': 'openai', 'url': 'localhost:8000'}, 'not an http'),
    ({'backend': 'fixed', 'fixed_verdict': 'ok'}, 'fixed verdict'),
])
def test_bad_settings_raise_config_errors(kwargs, match):
    with pytest.raises(VlmConfigError, match=match):
        build_filter(**kwargs)


def test_missing_model_directory_is_a_clear_error(tmp_path):
    with pytest.raises(VlmSetupError, match='does not exist'):
        build_filter('transformers', model=str(tmp_path / 'no-such-model'))


@pytest.mark.parametrize('url, endpoint', [
    ('http://gpu:8000', 'http://gpu:8000/v1/chat/completions'),
    ('http://gpu:8000/', 'http://gpu:8000/v1/chat/completions'),
    ('http://gpu:8000/v1', 'http://gpu:8000/v1/chat/completions'),
    ('http://gpu:11434/v1/', 'http://gpu:11434/v1/chat/completions'),
    ('https://api.x.org/openai/v1', 'https://api.x.org/openai/v1/chat/completions'),
    ('http://gpu:8000/v1/chat/completions', 'http://gpu:8000/v1/chat/completions'),
])
def test_chat_completions_url(url, endpoint):
    assert chat_completions_url(url) == endpoint


def test_vlm_only_baseline_asks_with_the_last_five_frames():
    seen = []

    class Recorder(FixedBackend):
        def complete(self, prompt, timeout):
            seen.append([int(im[0, 0, 0]) for im in prompt.images])
            return super().complete(prompt, timeout)

    base = VlmOnlyBaseline(SemanticFilter(Recorder('benign')), 'sort the blocks',
                           n_frames=5, frame_stride=2, query_every=3)
    verdicts = [base.push(rgb(value=i)) for i in range(15)]
    asked = [i for i, v in enumerate(verdicts) if v is not None]
    assert asked == [8, 11, 14]
    assert seen == [[0, 2, 4, 6, 8], [3, 5, 7, 9, 11], [6, 8, 10, 12, 14]]
    assert all(verdicts[i].verdict == 'benign' for i in asked)
    base.reset()
    assert base.push(rgb()) is None
