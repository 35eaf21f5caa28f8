"""Pictures of run folders: replays of trained robots as GIFs (`replay`) and fitness plots
(`plot`)."""
