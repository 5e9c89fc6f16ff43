import numpy as np
import pytest

from pagtm.vpr.retrieval import evaluate_descriptors, recall_at_n, search


def test_recall_on_hand_made_predictions():
    preds = np.array([
        [0, 1, 2, 3, 4],  # hit at 1
        [9, 8, 1, 0, 2],  # hit at 3 (positive 1)
        [5, 6, 7, 8, 9],  # never
        [3, 3, 3, 3, 2],  # hit at 5
    ])
    positives = [np.array([0]), np.array([1]), np.array([0, 1]), np.array([2])]
    rec = recall_at_n(preds, positives, values=(1, 2, 3, 5))
    assert rec == {1: 25.0, 2: 25.0, 3: 50.0, 5: 75.0}


def test_query_without_positive_counts_as_miss():
    rec = recall_at_n(np.array([[0], [1]]), [np.array([0]), np.array([], dtype=int)], values=(1,))
    assert rec == {1: 50.0}


def test_recall_from_similarity_matrix():
    # 3 queries x 4 database; similarity picks the argmax
    db = np.eye(4, dtype=np.float32)
    q = np.array([[0.9, 0.1, 0, 0], [0, 0.2, 0.9, 0.1], [0.5, 0.6, 0, 0]], dtype=np.float32)
    rec = evaluate_descriptors(db, q, [np.array([0]), np.array([1]), np.array([0])], values=(1, 2))
    # q0 ranks db0 first; q1 and q2 rank their positive second
    assert rec == {1: pytest.approx(100 / 3), 2: pytest.approx(100.0)}


def test_faiss_matches_brute_force():
    rng = np.random.default_rng(0)
    db, q = rng.normal(size=(200, 32)).astype(np.float32), rng.normal(size=(50, 32)).astype(np.float32)
    got = search(db, q, 10)
    dn = db / np.linalg.norm(db, axis=1, keepdims=True)
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    want = np.argsort(-(qn @ dn.T), axis=1)[:, :10]
    assert np.array_equal(got, want)
