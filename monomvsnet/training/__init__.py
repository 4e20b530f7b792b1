"""Training: the run config, the objective, the Trainer loop and its run folders and command line."""
