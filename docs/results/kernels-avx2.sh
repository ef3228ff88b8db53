# Source this before a command (`. docs/results/kernels-avx2.sh`) to compute with the kernels
# behind docs/results: 2 torch threads and AVX2 code in torch, oneDNN, MKL, numpy and OpenCV.
# On an x86-64 processor with AVX-512 the README's commands then print its tables bit for bit
# (docs/reproducing.md); on a 2-core AVX2 processor it changes nothing.
export ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2
export NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"
export OPENCV_CPU_DISABLE="AVX512-SKX,AVX512-CLX"
export OMP_NUM_THREADS=2
