"""Models: Flax T5, the conv + BiGRU seq2seq and the multimodal models, one interface."""
