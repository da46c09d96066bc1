"""Recovery of lost points: rollback to an anchor frame, re-detection from the query frame."""
