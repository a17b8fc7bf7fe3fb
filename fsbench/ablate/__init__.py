"""The paper's ablation tables (``fsbench ablate``): :mod:`.catalogue` holds the rows and the paper's
numbers, :mod:`.run` trains, predicts, scores and tabulates them."""
