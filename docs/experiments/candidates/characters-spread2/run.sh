#!/bin/bash
# Continue the shipped characters weights (6b5314000ae7) with val_clips=spread for 1000 more steps.
cd /work/main
exec python -m training.train --preset tiny out_dir=runs/spread2/train data_dir=../shared/data/quaternius/characters 'test_identities=["Casual_Male","Goblin_Male","Knight_Golden_Female","Witch"]' test_clips=5 test_seen_clips=false val_clips=spread frame_step=3 max_frames=16 steps=1000 eval_every=250 ckpt_every=50 threads=2 data_workers=2 model.local_k=8 model.augment_freqs=2 lambda_cover=0.5 model.n_blobs=24 model.point_normals=true model.n_points=2048 init_from=canor_core/models/characters.safetensors lr=0.0005 'ns_breaks=[0.0,0.0]' 'ns_values=[0.8,0.8,0.8]' lambda_skin=3.0 skin_tracks=1024
