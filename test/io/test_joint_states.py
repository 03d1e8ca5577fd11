"""What a frame waits for before its joint state is taken, in the bag reader and the node."""

from fidel_ros.io.joint_states import states_cover

ARM, GRIPPER, ALL = ('j1', 'j2'), ('finger',), ('j1', 'j2', 'finger')


def test_every_source_or_every_joint_of_it_has_a_state_after_the_frame() -> None:
    assert states_cover([ARM, GRIPPER], {ARM, GRIPPER})
    assert not states_cover([ARM, GRIPPER], {ARM})           # the gripper's is still to come
    assert states_cover([ARM, GRIPPER, ALL], {ARM, GRIPPER})  # ALL's joints: sent by the two
    assert not states_cover([ARM, ALL], {ARM})               # the finger: only ALL names it
    # the memory's joints only: a head's driver is not waited for
    assert states_cover([ARM, ('head_pan',)], {ARM}, joints=['j1', 'j2'])
    assert not states_cover([ARM, ('head_pan',)], {ARM})
    # a source naming no joints (positions by order) is covered by its own state only
    assert states_cover([()], {()}) and not states_cover([()], set())
    assert states_cover([], set())
