from pathlib import Path
from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
from fidel_ros.sim.toy import make_episode, JOINT_NAMES
from fidel_ros.io.bags import write_episode_bag
out = Path('/tmp/fx')
#generate_toy_scenarios(out / 'scen', n_demos=8, n_tests=0, seed=5, size=(64, 64), n_frames=16, progress=False)
ep = make_episode(777, n_frames=16, anomaly='displaced_object', size=(64, 64))
frames = ((1_735_689_600 * 10**9 + i * 100_000_000, rgb, j) for i, (rgb, j) in enumerate(zip(ep.frames, ep.joints)))
write_episode_bag(out / 'episode_v1', frames, joint_names=list(JOINT_NAMES))
