# ESPADA pipeline parameters: one section per stage, named like the stage (dvc.yaml lists each
# stage's own section). Parsed into frozen models in tasks/params.py; unknown keys are errors.
sample:
  task: transfer_cube
  episodes: 50
  seed: 0
  jitter: 0.3
  render: none

tracks:
  backend: oracle

relations:
  source: world
  z_scale: 1.0

seed_labels:
  backend: rules
  seed_episode: null   # null: the first episode (of --episodes when given)

gripper:             # gripper-event precision forcing (paper §C); seed_labels and propagate read it
  lookahead: 4
  threshold: 0.03

propagate:
  rho: auto          # band half-width b = floor(rho * max(T0, Tk)); a number (paper: 0.08) or "auto"
  snap_window: 12    # W: boundary snapping window, frames
  min_segment_s: 0.2 # shortest propagated segment, seconds (shorter spans are absorbed)

compile:
  factors:
    precision: 2
    casual: 4
  chunk_size: 100    # K: the policy's original chunk horizon (ACT default)

evaluate:            # espada evaluate policy (CPU profile: reduced state-based ACT)
  profile: cpu
  rollouts: 50
  steps: 3000
  chunk_size: 50     # K of the original policy; other conditions use K/2 or their compile's K'
