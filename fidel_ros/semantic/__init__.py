"""Semantic filtering: a VLM judges whether an anomalous frame is a failure or benign."""

from .backend import (Backend, BackendError, BackendHTTPError, BackendTimeout, NoneBackend,
                      Verdict, VlmConfigError, VlmSetupError)
from .baseline import VlmOnlyBaseline
from .filter import SemanticFilter, build_filter, check_policy
from .fixed import FixedBackend
from .openai_client import OpenAIBackend, chat_completions_url
from .prompt import (BASELINE_SCHEMA, BASELINE_SYSTEM_PROMPT, JUDGE_SCHEMA, SYSTEM_PROMPT,
                     Answer, CameraImages, InvalidRequestError, JudgeRequest, Prompt,
                     UnparseableAnswerError, build_baseline_prompt, build_judge_prompt,
                     parse_answer, parse_verdict)
from .transformers_backend import TransformersBackend

__all__ = [
    'BASELINE_SCHEMA', 'BASELINE_SYSTEM_PROMPT', 'JUDGE_SCHEMA', 'SYSTEM_PROMPT', 'Answer',
    'Backend', 'BackendError', 'BackendHTTPError', 'BackendTimeout', 'CameraImages',
    'FixedBackend', 'InvalidRequestError', 'JudgeRequest', 'NoneBackend', 'OpenAIBackend',
    'Prompt', 'SemanticFilter', 'TransformersBackend', 'UnparseableAnswerError', 'Verdict',
    'VlmConfigError', 'VlmOnlyBaseline', 'VlmSetupError',
    'build_baseline_prompt', 'build_filter', 'build_judge_prompt', 'chat_completions_url',
    'check_policy', 'parse_answer', 'parse_verdict',
]
