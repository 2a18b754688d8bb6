"""HAPFI: configuration (``config``, light: no torch), input tensors, tokenizer, the model and its checkpoint
folders. Import the modules themselves: the package imports nothing, so that ``config`` loads without torch."""
