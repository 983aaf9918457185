"""`python -m mjx_gcrl.expert`: train the ant's direction-following expert (see `train`)."""

from mjx_gcrl.expert.train import main

main()
