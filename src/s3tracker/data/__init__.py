"""Reading and writing video, datasets (STIR, SurgT), queries, and the synthetic benchmark."""
