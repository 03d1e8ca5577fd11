"""One VLM request shows every camera: each camera's reference, current frame and heatmap,
each image labelled with its camera; one camera's request is worded as before."""

import numpy as np
import pytest

from fidel_ros.semantic import CameraImages, InvalidRequestError, JudgeRequest
from fidel_ros.semantic import build_judge_prompt


def _rgb(value: int) -> np.ndarray:
    return np.full((8, 8, 3), value, np.uint8)


def _captions_and_images(prompt):
    """(the caption before each image, the image), in order."""
    out, caption = [], ''
    for part in prompt.parts:
        if isinstance(part, str):
            caption = part if part.startswith('Image') else caption
        else:
            out.append((caption, int(part[0, 0, 0])))
    return out


def test_every_cameras_images_are_sent_each_labelled_with_its_camera():
    request = JudgeRequest(task='stack', reference_rgb=_rgb(1), current_rgb=_rgb(2),
                           heatmap_rgb=_rgb(3), camera='fixed',
                           other_cameras=[CameraImages('wrist', _rgb(4), _rgb(5), _rgb(6))])
    prompt = build_judge_prompt(request)
    shown = _captions_and_images(prompt)
    assert [value for _, value in shown] == [1, 2, 3, 5, 4, 6]
    assert [caption.split(':')[0] for caption, _ in shown] == [
        'Image 1, reference of camera fixed', 'Image 2, current', 'Image 3, heatmap overlay '
        'of camera fixed', 'Image 4, reference of camera wrist', 'Image 5, current',
        'Image 6, heatmap overlay of camera wrist']
    assert 'current: camera wrist now' in shown[4][0]
    text = ''.join(p for p in prompt.parts if isinstance(p, str))
    assert 'The robot has 2 cameras (fixed, wrist)' in text
    assert 'the reference and the current frame of each camera' in text


def test_one_camera_is_asked_as_before():
    prompt = build_judge_prompt(JudgeRequest(task='stack', reference_rgb=_rgb(1),
                                             current_rgb=_rgb(2), heatmap_rgb=_rgb(3)))
    captions = [caption for caption, _ in _captions_and_images(prompt)]
    assert captions[1] == 'Image 2, current: the robot camera now.\n'
    assert captions[0].startswith('Image 1, reference: what an expert demonstration')
    assert not any('camera fixed' in c or 'cameras' in c for c in captions)


def test_a_malformed_image_of_another_camera_names_its_field():
    request = JudgeRequest(task='stack', reference_rgb=None, current_rgb=_rgb(2),
                           camera='fixed',
                           other_cameras=[CameraImages('wrist', np.zeros((8, 8)))])
    with pytest.raises(InvalidRequestError, match=r'other_cameras\[0\].current_rgb'):
        build_judge_prompt(request)
