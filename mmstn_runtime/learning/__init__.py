"""Learning the localiser: data, localiser, synthetic faces, training, evaluation, normalisation."""
