"""The token layout of DrivePI's prompts for one tokenizer: prefix ids, special-token ids, questions,
answers (cut where the heads write) and the written grid positions in a batch of token rows.

Example::

    layout = PromptLayout(tokenizer, config)
    ids = layout.question_ids("Is the position <OCC>(83, 99, 5)</OCC> occupied?")
    rows, cols, voxels = layout.written_positions(torch.tensor([ids]))
"""

from __future__ import annotations

import torch
from transformers import PreTrainedTokenizerBase

from . import prompts
from .config import DrivePIConfig
from .grounding import written_spans
from .tokenizer import stop_token_ids


class PromptLayout:
    """Everything about the prompt that depends on the tokenizer; made once when the tokenizer is attached."""

    def __init__(self, tokenizer: PreTrainedTokenizerBase, config: DrivePIConfig) -> None:
        vision_id = tokenizer.convert_tokens_to_ids(prompts.VISION_TOKEN)
        if vision_id is None or vision_id == tokenizer.unk_token_id:
            raise ValueError(f"the tokenizer has no {prompts.VISION_TOKEN} token; see tokenizer.add_drivepi_tokens")
        if len(tokenizer) > config.text_config.vocab_size:
            raise ValueError(f"tokenizer has {len(tokenizer)} tokens, more than the model's vocab {config.text_config.vocab_size}")
        self.tokenizer, self.grid = tokenizer, tuple(config.occupancy_grid)
        self.vision_id = vision_id
        ids = tokenizer(prompts.chat_prefix(config.num_scene_tokens), add_special_tokens=False).input_ids
        self.prefix_ids = torch.tensor(ids, dtype=torch.long)
        self.vision_start = int((self.prefix_ids == vision_id).nonzero().flatten()[0])
        self.stop_ids = frozenset(stop_token_ids(tokenizer))
        self.end_id = tokenizer.convert_tokens_to_ids(prompts.IM_END)
        self.occ_open_id, self.occ_close_id = tokenizer.convert_tokens_to_ids([prompts.OCC_OPEN, prompts.OCC_CLOSE])

    def question_ids(self, question: str) -> list[int]:
        """What follows the scene tokens: the question, then the opening of the answer (its last token is the answer slot)."""
        return self.tokenizer(prompts.chat_question(question), add_special_tokens=False).input_ids

    def answer_ids(self, answer: str) -> list[int]:
        """A reference answer as the model is trained on it: cut where the heads write, then ``<|im_end|>``."""
        ids: list[int] = []
        for text, _ in written_spans(answer):
            ids += self.tokenizer(text, add_special_tokens=False).input_ids
        return ids + [self.end_id]

    def written_positions(self, input_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every ``</OCC>`` closing one in-grid ``<OCC>(i, j, k)``: its row [N], column [N] and voxel [N, 3]."""
        closes = (input_ids == self.occ_close_id).nonzero().tolist()  # decode steps: almost always none
        found, places = [], []
        for row, col in closes:
            opens = (input_ids[row, :col] == self.occ_open_id).nonzero()
            if len(opens) == 0:
                continue
            voxels = prompts.parse_positions(self.tokenizer.decode(input_ids[row, int(opens[-1]) : col + 1].tolist()))
            if len(voxels) == 1 and all(0 <= v < n for v, n in zip(voxels[0], self.grid)):
                found.append((row, col))
                places.append(voxels[0])
        device = input_ids.device
        if not found:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty, torch.zeros(0, 3, dtype=torch.long, device=device)
        rows, cols = torch.tensor(found, device=device).T
        return rows, cols, torch.tensor(places, device=device)
