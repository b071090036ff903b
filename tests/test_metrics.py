import numpy as np

from ocnn_cli.lab.bench.metrics import (
    angle_error_deg,
    ground_truth_places,
    recall_distance,
    recall_tolerance,
    rotation_accuracy,
)


def test_ground_truth_is_nearest_exemplar():
    map_xy = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    queries = np.array([[0.2, 0.1], [0.9, 0.4], [4.0, 4.0]])
    assert ground_truth_places(queries, map_xy).tolist() == [0, 1, 2]


def test_recall_tolerance_on_hand_made_predictions():
    truth = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    predicted = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.5], [2.0, 0.0]])
    recall = recall_tolerance(predicted, truth, tolerances=(0.0, 0.3, 0.5, 1.0))
    np.testing.assert_allclose(recall, [0.25, 0.5, 0.75, 0.75])


def test_recall_distance_bins_by_query_distance():
    truth = np.zeros((4, 2))
    query = np.array([[0.1, 0.0], [0.7, 0.0], [0.8, 0.0], [2.5, 0.0]])
    predicted = np.array([[0.0, 0.0], [0.4, 0.0], [0.6, 0.0], [0.0, 0.0]])
    recall, counts = recall_distance(predicted, truth, query)
    assert counts.tolist() == [1, 2, 0, 0, 1]
    np.testing.assert_allclose(recall[[0, 1, 4]], [1.0, 0.5, 1.0])
    assert np.isnan(recall[2]) and np.isnan(recall[3])


def test_rotation_accuracy_wraps_around():
    assert angle_error_deg(350.0, 10.0) == 20.0
    # exemplar taken at yaw 10, query at yaw 350: the robot must turn right 20 degrees
    assert (
        rotation_accuracy(np.array([25.0, 200.0]), np.array([350.0, 0.0]), np.array([10.0, 0.0]))
        == 0.5
    )
