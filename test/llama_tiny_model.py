"""Write a tiny randomly initialised llama-architecture GGUF model (run with the Python that
has the `gguf` package, e.g. the llama-cpp-python server's): python llama_tiny_model.py OUT.

Byte-level BPE vocabulary (the 256 GPT-2 byte symbols, one merge, the ChatML specials), one
transformer block of width 64: enough for llama.cpp to load it, apply a grammar and answer.
Random weights, plus one bias: every token embedding shares a component that the output
layer maps to the '"' token, so greedy decoding emits quotes wherever it may. Left alone
the model writes a run of quotes (not a verdict); under a JSON-schema grammar every string closes
at once, so its answers are short and complete.
"""

import sys

import gguf
import numpy as np


def byte_symbols() -> list[str]:
    """GPT-2's bytes_to_unicode table, in byte order."""
    keep = list(range(ord('!'), ord('~') + 1)) + list(range(0xA1, 0xAD)) + \
        list(range(0xAE, 0x100))
    extra = iter(range(256, 512))
    return [chr(b) if b in keep else chr(next(extra)) for b in range(256)]


def write(path: str, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    tokens = byte_symbols() + ['\u0120t', '<|im_start|>', '<|im_end|>']
    types = [gguf.TokenType.NORMAL] * 257 + [gguf.TokenType.CONTROL] * 2
    n_vocab, n_embd, n_ff, n_head = len(tokens), 64, 128, 4
    writer = gguf.GGUFWriter(path, 'llama')
    writer.add_context_length(8192)
    writer.add_embedding_length(n_embd)
    writer.add_block_count(1)
    writer.add_feed_forward_length(n_ff)
    writer.add_head_count(n_head)
    writer.add_head_count_kv(n_head)
    writer.add_rope_dimension_count(n_embd // n_head)
    writer.add_layer_norm_rms_eps(1e-5)
    writer.add_file_type(gguf.LlamaFileType.ALL_F32)
    writer.add_tokenizer_model('gpt2')
    writer.add_tokenizer_pre('default')
    writer.add_token_list(tokens)
    writer.add_token_types(types)
    writer.add_token_merges(['\u0120 t'])
    writer.add_bos_token_id(n_vocab - 2)
    writer.add_eos_token_id(n_vocab - 1)
    writer.add_add_bos_token(False)

    def weight(*shape: int) -> np.ndarray:
        return (rng.standard_normal(shape) * 0.02).astype(np.float32)

    embedding = weight(n_vocab, n_embd)
    embedding[:, 0] = 1.0
    output = weight(n_vocab, n_embd)
    output[tokens.index('"'), 0] = 1.0
    writer.add_tensor('token_embd.weight', embedding)
    writer.add_tensor('blk.0.attn_norm.weight', np.ones(n_embd, np.float32))
    for name in ('attn_q', 'attn_k', 'attn_v', 'attn_output'):
        writer.add_tensor(f'blk.0.{name}.weight', weight(n_embd, n_embd))
    writer.add_tensor('blk.0.ffn_norm.weight', np.ones(n_embd, np.float32))
    writer.add_tensor('blk.0.ffn_gate.weight', weight(n_ff, n_embd))
    writer.add_tensor('blk.0.ffn_up.weight', weight(n_ff, n_embd))
    writer.add_tensor('blk.0.ffn_down.weight', weight(n_embd, n_ff))
    writer.add_tensor('output_norm.weight', np.ones(n_embd, np.float32))
    writer.add_tensor('output.weight', output)
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


if __name__ == '__main__':
    write(sys.argv[1])
