"""The shared inference engine: prefill, CoC decoding, the expert's flow-matching sampler,
streaming state, speculative reasoning and compiled stages. Imports nothing
from ``flashdrive_train.jobs``."""
