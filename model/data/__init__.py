"""The rubber-band data engine: a discrete elastic rod simulator, manipulation actions, partial
observations (the paper's masking augmentation and a fixed depth camera), and the on-disk dataset."""
