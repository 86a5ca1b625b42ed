"""The shared inference engine: prefill, CoC decoding, the expert's flow-matching sampler, and
(from later issues) streaming state, speculative reasoning and compiled stages. Imports nothing
from ``flashdrive_train.jobs``."""
