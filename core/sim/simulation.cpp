#include "cellalign/simulation.hpp"
