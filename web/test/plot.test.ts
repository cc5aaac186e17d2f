import assert from "node:assert/strict";
import { describe, it } from "node:test";
import { breakSpans, columnMax } from "../src/plot";

describe("plot helpers", () => {
  it("columnMax keeps the largest value of each column", () => {
    const v = [1, 5, 2, 8, 3, 0, 4, 4, 9];
    assert.deepEqual(Array.from(columnMax(v, 9, 9, 9)), v);
    assert.deepEqual(Array.from(columnMax(v, 9, 9, 3)), [5, 8, 9]);
    // Frames not loaded yet are NaN, not zero.
    const partial = Array.from(columnMax(v, 3, 9, 9));
    assert.deepEqual(partial.slice(0, 3), [1, 5, 2]);
    assert.ok(partial.slice(3).every(Number.isNaN));
  });

  it("breakSpans finds the broken frame ranges", () => {
    const g = [0, 0.06, 0.07, 0.01, 0.2, 0, 0.051];
    assert.deepEqual(breakSpans(g, g.length, 0.05), [[1, 3], [4, 5], [6, 7]]);
    assert.deepEqual(breakSpans(g, 3, 0.05), [[1, 3]]);
    assert.deepEqual(breakSpans([0, 0], 2, 0.05), []);
  });
});
