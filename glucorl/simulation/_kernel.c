/* Built at first use by glucorl.simulation.kernel (see there for flags and caching). */
#include <math.h>
#include <omp.h>

#define TILE 64           /* rows kept in cache together */
#define PARALLEL_TILES 8  /* fewer tiles run on the calling thread alone: no thread wake-ups */

#define REAL double
#define TANH tanh
#define FN(name) name##_f64
#include "_kernel.h"
#undef REAL
#undef TANH
#undef FN

#define REAL float
#define TANH tanhf
#define FN(name) name##_f32
#include "_kernel.h"

/* The number of OpenMP threads glucorl_advance_* runs B rows on when asked for `threads`. */
int glucorl_threads(long B, int threads) {
    int team = 1;
    long ntiles = (B + TILE - 1) / TILE;
#pragma omp parallel num_threads(threads) if (ntiles >= PARALLEL_TILES)
    {
#pragma omp single
        team = omp_get_num_threads();
    }
    return team;
}
