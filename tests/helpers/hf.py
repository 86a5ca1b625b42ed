"""transformers' processor on an hf_vlm folder, as the tests open it."""

import importlib.util

import pytest


def open_processor(folder):
    """``AutoProcessor.from_pretrained(folder)``. Without torchvision transformers cannot build any
    Qwen3-VL video processor (not even for Qwen's own folders), so one is stood in for it: the images'
    path (image processor, tokenizer, chat template, pad expansion) is the folder's either way."""
    from transformers import AutoProcessor

    if importlib.util.find_spec("torchvision") is not None:
        return AutoProcessor.from_pretrained(folder)
    from transformers import ProcessorMixin

    class NoVideoProcessor(dict):  # a dict: the processor's repr serialises its parts to JSON
        pass

    check = ProcessorMixin.check_argument_for_proper_class

    def allow_stand_in(self, name, arg):
        return None if isinstance(arg, NoVideoProcessor) else check(self, name, arg)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ProcessorMixin, "check_argument_for_proper_class", allow_stand_in)
        return AutoProcessor.from_pretrained(folder, video_processor=NoVideoProcessor())
