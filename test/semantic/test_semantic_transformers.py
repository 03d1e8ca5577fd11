"""The transformers backend end to end on a tiny randomly initialised Qwen2.5-VL."""

import numpy as np
import pytest

torch = pytest.importorskip('torch')
transformers = pytest.importorskip('transformers')

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers  # noqa: E402
from transformers import (PreTrainedTokenizerFast, Qwen2_5_VLConfig,  # noqa: E402
                          Qwen2_5_VLForConditionalGeneration)
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (  # noqa: E402
    Qwen2VLImageProcessorPil)

from fidel_ros.semantic import (JudgeRequest, SemanticFilter, TransformersBackend,  # noqa: E402
                                VlmConfigError, VlmSetupError, build_filter,
                                build_judge_prompt)

SPECIAL = ['<|endoftext|>', '<|im_start|>', '<|im_end|>', '<|vision_start|>', '<|vision_end|>',
           '<|image_pad|>', '<|video_pad|>']


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer with the Qwen special tokens, trained on a few strings."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=320, special_tokens=SPECIAL,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(['the robot arm moves the block to the bowl',
                             'image of the current camera frame and a heatmap'] * 4, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, eos_token='<|im_end|>',
                                   pad_token='<|endoftext|>')


def tiny_model(tokenizer) -> Qwen2_5_VLForConditionalGeneration:
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL}
    config = Qwen2_5_VLConfig(
        text_config=dict(
            vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128,
            num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
            max_position_embeddings=4096,
            rope_parameters={'rope_type': 'default', 'rope_theta': 10000.0,
                             'mrope_section': [2, 2, 4]},
            bos_token_id=ids['<|endoftext|>'], eos_token_id=ids['<|im_end|>'],
            pad_token_id=ids['<|endoftext|>']),
        vision_config=dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2,
                           out_hidden_size=64, fullatt_block_indexes=[1], window_size=56),
        image_token_id=ids['<|image_pad|>'], video_token_id=ids['<|video_pad|>'],
        vision_start_token_id=ids['<|vision_start|>'],
        vision_end_token_id=ids['<|vision_end|>'])
    torch.manual_seed(0)
    return Qwen2_5_VLForConditionalGeneration(config).eval()


@pytest.fixture(scope='module')
def parts():
    tokenizer = tiny_tokenizer()
    return (tiny_model(tokenizer), Qwen2VLImageProcessorPil(min_pixels=56 * 56,
                                                            max_pixels=112 * 112), tokenizer)


def request() -> JudgeRequest:
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    return JudgeRequest('move the block to the bowl', *images)


def test_chat_text_has_one_image_run_per_image(parts):
    model, processor, tokenizer = parts
    backend = TransformersBackend(model, processor, tokenizer, max_new_tokens=4)
    prompt = build_judge_prompt(request())
    grid = processor(images=prompt.images, return_tensors='pt')['image_grid_thw']
    text = backend.chat_text(prompt, grid)
    ids = tokenizer(text)['input_ids']
    image_id = tokenizer.convert_tokens_to_ids('<|image_pad|>')
    assert text.count('<|vision_start|>') == 3
    assert ids.count(image_id) == int(grid.prod(dim=1).sum()) // processor.merge_size ** 2
    assert text.startswith('<|im_start|>system\n') and text.endswith('<|im_start|>assistant\n')
    assert 'move the block to the bowl' in text


@pytest.mark.parametrize('on_error', ['failure', 'benign'])
def test_random_model_text_is_unparseable_and_gets_the_policy(parts, on_error):
    # min_new_tokens: a random model may emit <|im_end|> at once; we want text out.
    backend = TransformersBackend(*parts, max_new_tokens=12,
                                  generation_kwargs={'min_new_tokens': 12})
    f = SemanticFilter(backend, timeout=60.0, on_error=on_error)
    v = f.judge(request())
    assert v.backend == 'transformers'
    assert isinstance(v.raw_text, str) and v.raw_text
    assert (v.verdict, v.ok) == (on_error, False)
    assert v.error.startswith('unparseable answer')


def test_generation_is_bounded_in_tokens(parts):
    model, processor, tokenizer = parts
    backend = TransformersBackend(model, processor, tokenizer, max_new_tokens=3)
    prompt = build_judge_prompt(request())
    backend.complete(prompt, timeout=60.0)
    assert 1 <= backend.last_new_tokens <= 3
    longer = TransformersBackend(model, processor, tokenizer, max_new_tokens=30,
                                 generation_kwargs={'min_new_tokens': 30})
    longer.complete(prompt, timeout=60.0)
    assert longer.last_new_tokens == 30


def test_timeout_stops_generation(parts):
    backend = TransformersBackend(*parts, max_new_tokens=100000,
                                  generation_kwargs={'min_new_tokens': 100000})
    f = SemanticFilter(backend, timeout=0.3)
    v = f.judge(request())
    assert (v.verdict, v.ok) == ('failure', False)
    assert 'timeout' in v.error


def test_from_a_local_directory(parts, tmp_path):
    model, processor, tokenizer = parts
    model.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    tokenizer.save_pretrained(tmp_path)
    f = build_filter('transformers', model=str(tmp_path), max_new_tokens=6, timeout=60.0)
    loaded = f.backend
    assert isinstance(loaded, TransformersBackend)
    assert loaded.device.type == 'cpu'
    assert loaded.image_processor.size.longest_edge == 512 * 28 * 28
    v = f.judge(request())
    assert not v.ok and v.error.startswith('unparseable answer')


def test_directory_without_weights_says_how_to_supply_them(tmp_path):
    with pytest.raises(VlmSetupError, match='local model directory'):
        build_filter('transformers', model=str(tmp_path))


def test_uncached_hub_id_says_how_to_supply_weights():
    with pytest.raises(VlmSetupError, match='huggingface-cli download'):
        build_filter('transformers', model='nobody-here/no-such-vlm-xyz')


def test_tokenizer_without_qwen_tokens_is_rejected(parts):
    model, processor, _ = parts
    tok = Tokenizer(models.WordLevel({'a': 0, '[UNK]': 1}, unk_token='[UNK]'))
    plain = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token='[UNK]')
    with pytest.raises(VlmConfigError, match='no <|im_start|> token'):
        TransformersBackend(model, processor, plain)


def test_cuda_request_without_cuda_is_a_config_error():
    if torch.cuda.is_available():
        pytest.skip('CUDA present')
    with pytest.raises(VlmConfigError, match='CUDA is not available'):
        build_filter('transformers', model='Qwen/Qwen2.5-VL-7B-Instruct', device='cuda')


@pytest.mark.skipif(not torch.cuda.is_available(), reason='needs CUDA')
def test_runs_on_cuda(parts):
    model, processor, tokenizer = parts
    backend = TransformersBackend(tiny_model(tokenizer), processor, tokenizer,
                                  max_new_tokens=8, device='cuda')
    assert next(backend.model.parameters()).is_cuda
    v = SemanticFilter(backend, timeout=60.0).judge(request())
    assert not v.ok and v.error.startswith('unparseable answer')
